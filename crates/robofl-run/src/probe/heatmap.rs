//! The routing heatmap of `robofl probe`: expert usage by owner, one panel per layer and
//! path, labelled in the image itself, so that the PNG reads without the Markdown beside it.

use image::{Rgb, RgbImage};

use super::canvas::{blank, fill, text, text_width, GLYPH, INK};
use super::RoutingProfile;

const CELL: u32 = 16;
const GAP: u32 = 12;

/// Expert usage of one routing profile: one panel per layer and path (the profile's group
/// order, left to right, its name above it), owners as rows (names on the left, the
/// profile's order), expert slots as columns (numbered below), mean dense probability
/// from white (0) to dark blue (1), 16-pixel cells; a scale bar at the bottom.
pub fn usage_heatmap(profile: &RoutingProfile) -> RgbImage {
    let layout = Layout::of(profile);
    let (rows, cols) = (profile.owners.len() as u32, profile.experts as u32);
    let mut img = blank(layout.width, layout.height);
    for (r, owner) in profile.owners.iter().enumerate() {
        text(&mut img, GAP / 2, layout.top + r as u32 * CELL + (CELL - GLYPH) / 2, owner, INK);
    }
    for (b, (group, rows_of)) in profile.groups.iter().enumerate() {
        let (x0, _) = layout.cell(b, 0, 0);
        text(&mut img, x0, GAP, group, INK);
        for (r, owner) in rows_of.iter().enumerate() {
            for (c, u) in owner.usage.iter().enumerate() {
                let (x, y) = layout.cell(b, r, c);
                fill(&mut img, x, y, CELL - 1, CELL - 1, shade(*u));
            }
        }
        for c in 0..cols {
            let (x, _) = layout.cell(b, 0, c as usize);
            text(&mut img, x + (CELL - GLYPH) / 2, layout.top + rows * CELL + 4, &(c % 10).to_string(), INK);
        }
    }
    let y = layout.top + rows * CELL + 4 + GLYPH + GAP;
    scale_bar(&mut img, y, "1");
    text(&mut img, GAP / 2, y + CELL / 2 + 4, "expert usage (mean router probability)", INK);
    img
}

/// The colour scale at height `y`: white to dark blue in ten steps, from 0 to `top`.
fn scale_bar(img: &mut RgbImage, y: u32, top: &str) {
    text(img, GAP / 2, y, "0", INK);
    for step in 0..=10u32 {
        fill(img, GAP / 2 + GLYPH + 4 + step * CELL / 2, y, CELL / 2, CELL / 2, shade(step as f64 / 10.0));
    }
    text(img, GAP / 2 + GLYPH + 8 + 11 * CELL / 2, y, top, INK);
}

/// Where the heatmap's parts lie.
pub struct Layout {
    pub width: u32,
    pub height: u32,
    /// Top of the first owner's row.
    top: u32,
    /// Left of the first panel (after the owners' names).
    left: u32,
    panel_width: u32,
}

impl Layout {
    pub fn of(profile: &RoutingProfile) -> Self {
        let width_of = |s: &String| text_width(s);
        let left = profile.owners.iter().map(width_of).max().unwrap_or(0) + GAP;
        let panel_width =
            (profile.experts as u32 * CELL).max(profile.groups.keys().map(width_of).max().unwrap_or(0));
        let top = GAP + GLYPH + 4;
        let scale_text = 40 * GLYPH;
        let width = (left + profile.groups.len() as u32 * (panel_width + GAP) + GAP).max(scale_text + GAP);
        let height = top + profile.owners.len() as u32 * CELL + 4 + GLYPH + GAP + CELL / 2 + 4 + GLYPH + GAP;
        Layout { width, height, top, left, panel_width }
    }

    /// Top-left pixel of the cell of panel `block`, owner `row`, expert `col`.
    pub fn cell(&self, block: usize, row: usize, col: usize) -> (u32, u32) {
        (
            self.left + block as u32 * (self.panel_width + GAP) + col as u32 * CELL,
            self.top + row as u32 * CELL,
        )
    }
}

/// The colour of usage `v` (white at 0, dark blue at 1).
pub fn shade(v: f64) -> Rgb<u8> {
    let v = v.clamp(0.0, 1.0);
    let mix = |white: f64, full: f64| (white + (full - white) * v).round() as u8;
    Rgb([mix(255.0, 8.0), mix(255.0, 48.0), mix(255.0, 107.0)])
}

/// Where a weights heatmap's cells lie: rows of labelled values, one column per slot.
pub struct WeightsLayout {
    pub width: u32,
    pub height: u32,
    top: u32,
    left: u32,
}

impl WeightsLayout {
    pub fn of(rows: &[(String, Vec<f64>)], columns: usize, title: &str) -> Self {
        let left = rows.iter().map(|(name, _)| text_width(name)).max().unwrap_or(0) + GAP;
        let top = GAP + GLYPH + 4 + GLYPH + 4;
        let width = (left + columns as u32 * CELL + GAP).max(text_width(title) + GAP).max(40 * GLYPH);
        let height = top + rows.len() as u32 * CELL + 4 + GLYPH + GAP + CELL / 2 + GAP;
        WeightsLayout { width, height, top, left }
    }

    /// Top-left pixel of the cell of `row`, slot `col`.
    pub fn cell(&self, row: usize, col: usize) -> (u32, u32) {
        (self.left + col as u32 * CELL, self.top + row as u32 * CELL)
    }
}

/// A heatmap of per-row weights (PCEA's `w̃_m`: a row per module triplet, a column per
/// expert slot), white at 0 to dark blue at `scale_max` (the largest weight shown, so that
/// weights near 1/E still differ); values that are not finite are drawn grey.
pub fn weights_heatmap(title: &str, rows: &[(String, Vec<f64>)], columns: usize, scale_max: f64) -> RgbImage {
    let layout = WeightsLayout::of(rows, columns, title);
    let mut img = blank(layout.width, layout.height);
    text(&mut img, GAP / 2, GAP, title, INK);
    let top_of_grid = layout.top;
    for c in 0..columns {
        let (x, _) = layout.cell(0, c);
        text(&mut img, x + (CELL - GLYPH) / 2, top_of_grid - GLYPH - 4, &(c % 10).to_string(), INK);
    }
    for (r, (name, values)) in rows.iter().enumerate() {
        text(&mut img, GAP / 2, layout.top + r as u32 * CELL + (CELL - GLYPH) / 2, name, INK);
        for (c, v) in values.iter().take(columns).enumerate() {
            let (x, y) = layout.cell(r, c);
            fill(&mut img, x, y, CELL - 1, CELL - 1, weight_shade(*v, scale_max));
        }
    }
    let y = layout.top + rows.len() as u32 * CELL + 4 + GLYPH;
    scale_bar(&mut img, y, &super::canvas::tick_label(usable_scale(scale_max)));
    img
}

/// The colour of weight `v` on a scale from 0 to `scale_max` (grey when not finite).
pub fn weight_shade(v: f64, scale_max: f64) -> Rgb<u8> {
    if !v.is_finite() {
        return Rgb([160, 160, 160]);
    }
    shade(v / usable_scale(scale_max))
}

/// The top of a weights scale: `scale_max`, or 1 where it is not a positive number.
fn usable_scale(scale_max: f64) -> f64 {
    if scale_max.is_finite() && scale_max > 0.0 {
        scale_max
    } else {
        1.0
    }
}
