//! The routing heatmap of `robofl probe`: expert usage by owner, one panel per layer and
//! path, labelled in the image itself (an 8×8 bitmap font), so that the PNG reads without
//! the Markdown beside it.

use font8x8::{UnicodeFonts, BASIC_FONTS};
use image::{Rgb, RgbImage};

use super::RoutingProfile;

const CELL: u32 = 16;
const GAP: u32 = 12;
const GLYPH: u32 = 8;
const INK: Rgb<u8> = Rgb([0, 0, 0]);

/// Expert usage of one routing profile: one panel per layer and path (the profile's group
/// order, left to right, its name above it), owners as rows (names on the left, the
/// profile's order), expert slots as columns (numbered below), mean dense probability
/// from white (0) to dark blue (1), 16-pixel cells; a scale bar at the bottom.
pub fn usage_heatmap(profile: &RoutingProfile) -> RgbImage {
    let layout = Layout::of(profile);
    let (rows, cols) = (profile.owners.len() as u32, profile.experts as u32);
    let mut img = RgbImage::from_pixel(layout.width.max(1), layout.height.max(1), Rgb([255, 255, 255]));
    for (r, owner) in profile.owners.iter().enumerate() {
        text(&mut img, GAP / 2, layout.top + r as u32 * CELL + (CELL - GLYPH) / 2, owner);
    }
    for (b, (group, rows_of)) in profile.groups.iter().enumerate() {
        let (x0, _) = layout.cell(b, 0, 0);
        text(&mut img, x0, GAP, group);
        for (r, owner) in rows_of.iter().enumerate() {
            for (c, u) in owner.usage.iter().enumerate() {
                let (x, y) = layout.cell(b, r, c);
                fill(&mut img, x, y, CELL - 1, CELL - 1, shade(*u));
            }
        }
        for c in 0..cols {
            let (x, _) = layout.cell(b, 0, c as usize);
            text(&mut img, x + (CELL - GLYPH) / 2, layout.top + rows * CELL + 4, &(c % 10).to_string());
        }
    }
    // The scale: 0 to 1 in ten steps.
    let y = layout.top + rows * CELL + 4 + GLYPH + GAP;
    text(&mut img, GAP / 2, y, "0");
    for step in 0..=10u32 {
        fill(
            &mut img,
            GAP / 2 + GLYPH + 4 + step * CELL / 2,
            y,
            CELL / 2,
            CELL / 2,
            shade(step as f64 / 10.0),
        );
    }
    text(&mut img, GAP / 2 + GLYPH + 8 + 11 * CELL / 2, y, "1");
    text(&mut img, GAP / 2, y + CELL / 2 + 4, "expert usage (mean router probability)");
    img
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
        let chars = |s: &String| s.chars().count() as u32;
        let left = profile.owners.iter().map(chars).max().unwrap_or(0) * GLYPH + GAP;
        let panel_width =
            (profile.experts as u32 * CELL).max(profile.groups.keys().map(chars).max().unwrap_or(0) * GLYPH);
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

/// A rectangle, clipped to the image.
fn fill(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, color: Rgb<u8>) {
    for dy in 0..h {
        for dx in 0..w {
            if x + dx < img.width() && y + dy < img.height() {
                img.put_pixel(x + dx, y + dy, color);
            }
        }
    }
}

/// `s` in the 8×8 font from `(x, y)`, top left; characters without a glyph as `?`,
/// clipped to the image.
fn text(img: &mut RgbImage, x: u32, y: u32, s: &str) {
    for (i, ch) in s.chars().enumerate() {
        let glyph = BASIC_FONTS.get(ch).or_else(|| BASIC_FONTS.get('?')).unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..GLYPH {
                let (px, py) = (x + i as u32 * GLYPH + col, y + row as u32);
                if bits >> col & 1 == 1 && px < img.width() && py < img.height() {
                    img.put_pixel(px, py, INK);
                }
            }
        }
    }
}
