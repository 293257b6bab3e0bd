//! The probe's charts beside the routing heatmap: route displacement against action
//! displacement per method, layer and path (the paper's coupling probes), FARD's teacher
//! reliability and PCEA's global weights over the rounds, and PCEA's per-module weights.

use std::collections::{BTreeMap, BTreeSet};

use image::RgbImage;
use robofl_adapters::pcea::PceaWeights;
use serde::Serialize;

use super::canvas::{blank, fill, line, series_colour, text, text_width, Axes, GLYPH, INK};
use super::heatmap::weights_heatmap;
use super::Coupling;

/// What the probe measured of one server MoE checkpoint of a round.
#[derive(Clone, Debug, Serialize)]
pub struct RoundEvidence {
    pub round: usize,
    /// FARD's teacher reliability on the probe frames, per module triplet.
    pub fard_reliability: BTreeMap<String, f64>,
    /// PCEA's weights from the round's evidence (`None`: the method runs without PCEA).
    pub pcea: Option<PceaWeights>,
}

const PANEL_W: u32 = 176;
const PANEL_H: u32 = 128;
/// Room left of a panel for the y tick labels, and between panels.
const MARGIN: u32 = 7 * GLYPH;
const TOP: u32 = 3 * GLYPH + 4;

/// Where each panel of a row of panels lies.
fn panel_axes(index: usize, x_range: (f64, f64), y_range: (f64, f64)) -> Axes {
    Axes {
        x: MARGIN + index as u32 * (PANEL_W + MARGIN),
        y: TOP,
        width: PANEL_W,
        height: PANEL_H,
        x_range,
        y_range,
    }
}

/// The upper end of a range from 0 that shows every finite value of `values`, with a
/// tenth to spare (1 when none is positive).
fn upper(values: impl Iterator<Item = f64>) -> f64 {
    let max = values.filter(|v| v.is_finite()).fold(0.0, f64::max);
    if max > 0.0 {
        max * 1.1
    } else {
        1.0
    }
}

const COUPLING_AXES: &str = "x: route displacement (TV of mixing weights); y: action displacement (RMS)";
const COUPLING_OWNERS: &str = "capital: over every frame; small, paler: one owner (family or server task)";
const ROUNDS_AXES: &str = "x: round; reliability: mean over module triplets, bar min to max";
const PCEA_LEGEND: &str = "PCEA: w per expert slot; dashed: 1/E";

/// The letter that marks a coupling probe in the chart: its name's first letter.
pub fn probe_marker(probe: &str) -> char {
    probe.chars().next().map_or('?', |c| c.to_ascii_uppercase())
}

/// The layout of [`coupling_figure`]: one panel per layer and path, route displacement
/// (x, 0 to 1: a total-variation distance) against action displacement (y, 0 to the
/// largest measured).
pub struct CouplingLayout {
    pub groups: Vec<String>,
    pub panels: Vec<Axes>,
    pub width: u32,
    pub height: u32,
}

impl CouplingLayout {
    pub fn of(methods: &[(String, Vec<Coupling>)]) -> Self {
        let groups: BTreeSet<&String> =
            methods.iter().flat_map(|(_, p)| p.iter().flat_map(|c| c.route.keys())).collect();
        let groups: Vec<String> = groups.into_iter().cloned().collect();
        let actions = methods
            .iter()
            .flat_map(|(_, p)| p.iter().flat_map(|c| c.by_owner.iter().map(|o| o.action).chain([c.action])));
        let y_max = upper(actions);
        let panels: Vec<Axes> = (0..groups.len()).map(|i| panel_axes(i, (0.0, 1.0), (0.0, y_max))).collect();
        let legend_rows = methods.len() as u32 + probes(methods).len() as u32 + 3;
        let legend = text_width(COUPLING_AXES).max(text_width(COUPLING_OWNERS));
        let width = (MARGIN + groups.len() as u32 * (PANEL_W + MARGIN)).max(MARGIN + legend + GLYPH);
        let height = TOP + PANEL_H + 3 * GLYPH + legend_rows * (GLYPH + 4) + GLYPH;
        CouplingLayout { groups, panels, width, height }
    }

    /// Where the marker of a probe's point sits: the pixel of (route, action) in the
    /// group's panel.
    pub fn point(&self, group: &str, route: f64, action: f64) -> Option<(i64, i64)> {
        let i = self.groups.iter().position(|g| g == group)?;
        self.panels[i].pixel(route, action)
    }
}

fn probes(methods: &[(String, Vec<Coupling>)]) -> Vec<String> {
    let mut seen: Vec<String> = Vec::new();
    for c in methods.iter().flat_map(|(_, p)| p) {
        if !seen.contains(&c.probe) {
            seen.push(c.probe.clone());
        }
    }
    seen
}

/// Route displacement against action displacement, one panel per layer and path, each
/// probe a letter (its name's first) in its method's colour, a legend below. A coupled
/// path moves the actions when its routes move: its intervention points sit high where
/// they sit right.
pub fn coupling_figure(methods: &[(String, Vec<Coupling>)]) -> RgbImage {
    let layout = CouplingLayout::of(methods);
    let mut img = blank(layout.width, layout.height);
    for (group, axes) in layout.groups.iter().zip(&layout.panels) {
        axes.draw_frame(&mut img, group, &[0.0, 0.5, 1.0]);
    }
    // Each owner's point first, as a small letter in a paler shade, then the probe's point
    // over all frames on top.
    for (m, (_, probes)) in methods.iter().enumerate() {
        let pale = tint(series_colour(m));
        for probe in probes {
            let marker = probe_marker(&probe.probe).to_ascii_lowercase().to_string();
            for owner in &probe.by_owner {
                for (group, route) in &owner.route {
                    if let Some((x, y)) = layout.point(group, *route, owner.action) {
                        text(&mut img, (x - 3).max(0) as u32, (y - 4).max(0) as u32, &marker, pale);
                    }
                }
            }
        }
    }
    for (m, (_, probes)) in methods.iter().enumerate() {
        for probe in probes {
            let marker = probe_marker(&probe.probe).to_string();
            for (group, route) in &probe.route {
                if let Some((x, y)) = layout.point(group, *route, probe.action) {
                    let (x, y) = ((x - 3).max(0) as u32, (y - 3).max(0) as u32);
                    text(&mut img, x, y, &marker, series_colour(m));
                }
            }
        }
    }
    let mut y = TOP + PANEL_H + 3 * GLYPH;
    text(&mut img, MARGIN, y, COUPLING_AXES, INK);
    y += GLYPH + 4;
    for (m, (name, _)) in methods.iter().enumerate() {
        fill(&mut img, MARGIN, y, GLYPH, GLYPH, series_colour(m));
        text(&mut img, MARGIN + GLYPH + 4, y, name, INK);
        y += GLYPH + 4;
    }
    for probe in probes(methods) {
        text(&mut img, MARGIN, y, &format!("{} {probe}", probe_marker(&probe)), INK);
        y += GLYPH + 4;
    }
    text(&mut img, MARGIN, y, COUPLING_OWNERS, INK);
    img
}

/// Halfway between `c` and white.
fn tint(c: image::Rgb<u8>) -> image::Rgb<u8> {
    image::Rgb(c.0.map(|v| ((u16::from(v) + 255) / 2) as u8))
}

/// The layout of [`rounds_figure`]: FARD's reliability over the rounds (left) and, where
/// the method ran PCEA, its global weights per expert (right).
pub struct RoundsLayout {
    pub reliability: Axes,
    pub pcea: Option<Axes>,
    pub width: u32,
    pub height: u32,
}

impl RoundsLayout {
    pub fn of(rounds: &[RoundEvidence]) -> Self {
        let first = rounds.iter().map(|r| r.round).min().unwrap_or(1) as f64;
        let last = rounds.iter().map(|r| r.round).max().unwrap_or(1) as f64;
        // Half a round of room on either side, so that no point sits on the frame.
        let x_range = (first - 0.5, last + 0.5);
        let reliability_max = upper(rounds.iter().flat_map(|r| r.fard_reliability.values().copied()));
        let reliability = panel_axes(0, x_range, (0.0, reliability_max));
        let weights: Vec<f64> =
            rounds.iter().filter_map(|r| r.pcea.as_ref()).flat_map(|p| p.global.clone()).collect();
        let pcea = (!weights.is_empty()).then(|| panel_axes(1, x_range, (0.0, upper(weights.into_iter()))));
        let experts =
            rounds.iter().filter_map(|r| r.pcea.as_ref()).map(|p| p.global.len()).max().unwrap_or(0);
        let panels = if pcea.is_some() { 2 } else { 1 };
        let width = (MARGIN + panels * (PANEL_W + MARGIN)).max(MARGIN + text_width(ROUNDS_AXES) + GLYPH);
        let legend_rows = 2 + experts.div_ceil(4) as u32;
        let height = TOP + PANEL_H + 3 * GLYPH + legend_rows * (GLYPH + 4) + GLYPH;
        RoundsLayout { reliability, pcea, width, height }
    }
}

/// FARD's teacher reliability per round (its mean over module triplets, joined by a line,
/// and the min–max span as a bar) and PCEA's global weights `w̄_e` per round, one line per
/// expert slot with `1/E` dashed; a legend below.
pub fn rounds_figure(rounds: &[RoundEvidence]) -> RgbImage {
    let layout = RoundsLayout::of(rounds);
    let mut img = blank(layout.width, layout.height);
    // At most about eight labelled rounds, the last always, so that labels never overlap.
    let step = rounds.len().div_ceil(8).max(1);
    let ticks: Vec<f64> = rounds
        .iter()
        .enumerate()
        .filter(|(i, _)| (i % step == 0 && rounds.len() - 1 - i >= step / 2) || i + 1 == rounds.len())
        .map(|(_, r)| r.round as f64)
        .collect();
    let axes = layout.reliability;
    axes.draw_frame(&mut img, "FARD teacher reliability", &ticks);
    let mut previous = None;
    for r in rounds {
        let values: Vec<f64> = r.fard_reliability.values().copied().filter(|v| v.is_finite()).collect();
        if values.is_empty() {
            previous = None;
            continue;
        }
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let (lo, hi) =
            values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let u = r.round as f64;
        if let (Some(low), Some(high)) = (axes.pixel(u, lo), axes.pixel(u, hi)) {
            // A bar one pixel beside the round's grid line, with caps, so that neither hides the other.
            let (low, high) = ((low.0 + 1, low.1), (high.0 + 1, high.1));
            line(&mut img, low, high, 1, series_colour(0));
            line(&mut img, (low.0 - 3, low.1), (low.0 + 3, low.1), 1, series_colour(0));
            line(&mut img, (high.0 - 3, high.1), (high.0 + 3, high.1), 1, series_colour(0));
        }
        if let Some(p) = axes.pixel(u, mean) {
            if let Some(q) = previous {
                line(&mut img, q, p, 2, series_colour(0));
            }
            fill(&mut img, (p.0 - 2).max(0) as u32, (p.1 - 2).max(0) as u32, 5, 5, series_colour(0));
            previous = Some(p);
        }
    }
    let mut y = TOP + PANEL_H + 3 * GLYPH;
    text(&mut img, MARGIN, y, ROUNDS_AXES, INK);
    y += GLYPH + 4;
    let Some(axes) = layout.pcea else {
        text(&mut img, MARGIN, y, "no PCEA evidence: the method runs without PCEA", INK);
        return img;
    };
    axes.draw_frame(&mut img, "PCEA global weights", &ticks);
    let experts = rounds.iter().filter_map(|r| r.pcea.as_ref()).map(|p| p.global.len()).max().unwrap_or(0);
    if experts > 0 {
        // 1/E, dashed: the weights of a conversion that cannot tell the experts apart.
        let uniform = 1.0 / experts as f64;
        if let (Some(a), Some(b)) = (axes.pixel(axes.x_range.0, uniform), axes.pixel(axes.x_range.1, uniform))
        {
            let mut x = a.0;
            while x < b.0 {
                line(&mut img, (x, a.1), ((x + 3).min(b.0), a.1), 1, INK);
                x += 8;
            }
        }
    }
    for e in 0..experts {
        let points: Vec<(i64, i64)> = rounds
            .iter()
            .filter_map(|r| Some((r.round as f64, *r.pcea.as_ref()?.global.get(e)?)))
            .filter_map(|(u, w)| axes.pixel(u, w))
            .collect();
        for pair in points.windows(2) {
            line(&mut img, pair[0], pair[1], 1, series_colour(e));
        }
        for p in &points {
            fill(&mut img, (p.0 - 1).max(0) as u32, (p.1 - 1).max(0) as u32, 3, 3, series_colour(e));
        }
    }
    text(&mut img, MARGIN, y, PCEA_LEGEND, INK);
    y += GLYPH + 4;
    for e in 0..experts {
        let x = MARGIN + (e % 4) as u32 * 12 * GLYPH;
        let row_y = y + (e / 4) as u32 * (GLYPH + 4);
        fill(&mut img, x, row_y, GLYPH, GLYPH, series_colour(e));
        text(&mut img, x + GLYPH + 4, row_y, &format!("e{e}"), INK);
    }
    img
}

/// PCEA's per-module weights `w̃_m` of one round as a heatmap, a row per module triplet
/// (name and agreement `ā_m`), a column per expert slot.
pub fn pcea_figure(round: usize, weights: &PceaWeights) -> RgbImage {
    let rows = pcea_rows(weights);
    let largest =
        rows.iter().flat_map(|(_, w)| w.iter().copied()).filter(|v| v.is_finite()).fold(0.0, f64::max);
    weights_heatmap(&pcea_title(round), &rows, weights.global.len(), largest)
}

/// The heatmap rows of [`pcea_figure`]: each triplet's label (name and agreement) and weights.
pub(crate) fn pcea_rows(weights: &PceaWeights) -> Vec<(String, Vec<f64>)> {
    weights
        .triplets
        .iter()
        .map(|(name, w)| {
            let agreement = weights.agreement.get(name).map_or("-".to_string(), |a| format!("{a:.3}"));
            (format!("{name} a={agreement}"), w.clone())
        })
        .collect()
}

pub(crate) fn pcea_title(round: usize) -> String {
    format!("PCEA per-module weights, round {round} (row: module, agreement a)")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::probe::heatmap::{weight_shade, WeightsLayout};
    use crate::probe::OwnerDisplacement;

    fn probe(name: &str, action: f64, routes: &[(&str, f64)]) -> Coupling {
        let route: BTreeMap<String, f64> = routes.iter().map(|(g, r)| (g.to_string(), *r)).collect();
        // One owner halfway to the origin.
        let half = OwnerDisplacement {
            owner: "family".into(),
            route: route.iter().map(|(g, r)| (g.clone(), r / 2.0)).collect(),
            action: action / 2.0,
        };
        Coupling {
            probe: name.into(),
            route,
            action,
            by_owner: vec![half],
            pooled_correlation: BTreeMap::new(),
        }
    }

    /// Whether the glyph box whose top left is 3 pixels up-left of `p` holds `colour`.
    fn marked(img: &RgbImage, p: (i64, i64), colour: image::Rgb<u8>) -> bool {
        let (x0, y0) = ((p.0 - 3).max(0) as u32, (p.1 - 3).max(0) as u32);
        (x0..x0 + GLYPH).any(|x| {
            (y0..y0 + GLYPH).any(|y| x < img.width() && y < img.height() && *img.get_pixel(x, y) == colour)
        })
    }

    #[test]
    fn every_probe_is_marked_where_its_displacements_put_it_in_its_methods_colour() {
        let methods = vec![
            (
                "mosaic".to_string(),
                vec![
                    probe("instruction-swap", 0.9, &[("layers.0.act", 0.3), ("state_proj", 0.1)]),
                    probe("uniform-action-router", 0.2, &[("layers.0.act", 0.8), ("state_proj", 0.7)]),
                ],
            ),
            (
                "mosaic-fard".to_string(),
                vec![probe("scrambled-action-router", 0.5, &[("layers.0.act", 0.55)])],
            ),
        ];
        let img = coupling_figure(&methods);
        let layout = CouplingLayout::of(&methods);
        assert_eq!((img.width(), img.height()), (layout.width, layout.height));
        assert_eq!(layout.groups, ["layers.0.act", "state_proj"]);
        for (m, (_, probes)) in methods.iter().enumerate() {
            for p in probes {
                for (group, route) in &p.route {
                    let at = layout.point(group, *route, p.action).unwrap();
                    assert!(marked(&img, at, series_colour(m)), "{} at {group}", p.probe);
                    let owner = &p.by_owner[0];
                    let at = layout.point(group, owner.route[group], owner.action).unwrap();
                    assert!(
                        marked(&img, (at.0, at.1 - 1), tint(series_colour(m))),
                        "{}'s owner at {group}",
                        p.probe
                    );
                }
            }
        }
        // The largest action displacement fits inside its panel.
        let top = layout.point("layers.0.act", 0.3, 0.9).unwrap();
        assert!(top.1 > i64::from(layout.panels[0].y));
        assert_eq!(probe_marker("scrambled-action-router"), 'S');
    }

    #[test]
    fn charts_of_missing_or_broken_values_draw_what_there_is() {
        let broken =
            vec![("m".to_string(), vec![probe("instruction-swap", f64::NAN, &[("g", f64::INFINITY)])])];
        let layout = CouplingLayout::of(&broken);
        assert_eq!(layout.point("g", f64::INFINITY, f64::NAN), None);
        let _ = coupling_figure(&broken);
        let _ = coupling_figure(&[]);
        let _ = rounds_figure(&[]);
        let nan_round = RoundEvidence {
            round: 1,
            fard_reliability: [("a".to_string(), f64::NAN)].into(),
            pcea: Some(PceaWeights {
                global: vec![f64::NAN, 0.5],
                triplets: BTreeMap::new(),
                agreement: BTreeMap::new(),
            }),
        };
        let _ = rounds_figure(&[nan_round]);
    }

    fn round(round: usize, reliability: [f64; 2], global: Option<Vec<f64>>) -> RoundEvidence {
        RoundEvidence {
            round,
            fard_reliability: [("t0".to_string(), reliability[0]), ("t1".to_string(), reliability[1])].into(),
            pcea: global.map(|g| PceaWeights {
                triplets: [("layers.0.attn".to_string(), g.clone())].into(),
                agreement: [("layers.0.attn".to_string(), 0.25)].into(),
                global: g,
            }),
        }
    }

    #[test]
    fn reliability_and_pcea_weights_are_drawn_per_round() {
        let rounds = vec![
            round(1, [0.01, 0.03], Some(vec![0.2, 0.8])),
            round(2, [0.05, 0.07], Some(vec![0.3, 0.7])),
            round(3, [0.08, 0.12], Some(vec![0.4, 0.6])),
        ];
        let layout = RoundsLayout::of(&rounds);
        let img = rounds_figure(&rounds);
        assert_eq!((img.width(), img.height()), (layout.width, layout.height));
        let pcea = layout.pcea.expect("PCEA evidence gives the weights panel");
        for r in &rounds {
            let mean = r.fard_reliability.values().sum::<f64>() / 2.0;
            let (x, y) = layout.reliability.pixel(r.round as f64, mean).unwrap();
            assert_eq!(*img.get_pixel(x as u32, y as u32), series_colour(0), "round {}", r.round);
            for (e, w) in r.pcea.as_ref().unwrap().global.iter().enumerate() {
                let (x, y) = pcea.pixel(r.round as f64, *w).unwrap();
                assert_eq!(*img.get_pixel(x as u32, y as u32), series_colour(e), "round {}, e{e}", r.round);
            }
        }
        // Without PCEA there is no weights panel: nothing is drawn where it would be.
        let plain: Vec<RoundEvidence> = (1..=3).map(|i| round(i, [0.1, 0.2], None)).collect();
        assert!(RoundsLayout::of(&plain).pcea.is_none());
        let plain_img = rounds_figure(&plain);
        let (x, y) = (pcea.x + pcea.width / 2, pcea.y + pcea.height / 2);
        assert!(x >= plain_img.width() || *plain_img.get_pixel(x, y) == crate::probe::canvas::WHITE);
    }

    #[test]
    fn every_pcea_cell_shows_its_weight_against_the_largest() {
        let weights = PceaWeights {
            global: vec![0.5, 0.3, 0.2],
            triplets: [("a".to_string(), vec![0.6, 0.3, 0.1]), ("b".to_string(), vec![0.2, 0.2, 0.6])].into(),
            agreement: [("a".to_string(), 0.4)].into(),
        };
        let img = pcea_figure(2, &weights);
        let (rows, title) = (pcea_rows(&weights), pcea_title(2));
        let layout = WeightsLayout::of(&rows, 3, &title);
        assert_eq!((img.width(), img.height()), (layout.width, layout.height));
        for (r, (_, w)) in weights.triplets.iter().enumerate() {
            for (c, v) in w.iter().enumerate() {
                let (x, y) = layout.cell(r, c);
                assert_eq!(*img.get_pixel(x + 7, y + 7), weight_shade(*v, 0.6), "row {r}, slot {c}");
            }
        }
        assert_eq!(weight_shade(0.6, 0.6), weight_shade(1.0, 1.0));
    }
}
