//! Drawing for the probe's PNG figures: rectangles, lines and text in an 8×8 bitmap font,
//! all clipped to the image, so that a figure labels itself and reads without the Markdown
//! beside it. (No plotting crate: the figures are a few panels of cells, points and lines,
//! and every plotting crate that draws text needs a font file at run time.)

use font8x8::{UnicodeFonts, BASIC_FONTS};
use image::{Rgb, RgbImage};

/// Width and height of one character.
pub const GLYPH: u32 = 8;
pub const INK: Rgb<u8> = Rgb([0, 0, 0]);
pub const GRID: Rgb<u8> = Rgb([200, 200, 200]);
pub const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

/// Colours told apart on white, one per method or expert (cycled beyond eight).
const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

/// The `i`-th colour of the palette.
pub fn series_colour(i: usize) -> Rgb<u8> {
    Rgb(PALETTE[i % PALETTE.len()])
}

/// A white image of at least 1×1 pixels.
pub fn blank(width: u32, height: u32) -> RgbImage {
    RgbImage::from_pixel(width.max(1), height.max(1), WHITE)
}

/// Pixels of `s` in the font.
pub fn text_width(s: &str) -> u32 {
    s.chars().count() as u32 * GLYPH
}

/// A rectangle.
pub fn fill(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, colour: Rgb<u8>) {
    for dy in 0..h {
        for dx in 0..w {
            put(img, i64::from(x + dx), i64::from(y + dy), colour);
        }
    }
}

/// `s` from `(x, y)`, top left; characters without a glyph as `?`.
pub fn text(img: &mut RgbImage, x: u32, y: u32, s: &str, colour: Rgb<u8>) {
    for (i, ch) in s.chars().enumerate() {
        let glyph = BASIC_FONTS.get(ch).or_else(|| BASIC_FONTS.get('?')).unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..GLYPH {
                if bits >> col & 1 == 1 {
                    let px = i64::from(x) + i64::from(i as u32 * GLYPH + col);
                    put(img, px, i64::from(y) + row as i64, colour);
                }
            }
        }
    }
}

/// A straight line from `(x0, y0)` to `(x1, y1)`, both ends included (Bresenham); `width`
/// pixels thick, growing right and down.
pub fn line(img: &mut RgbImage, from: (i64, i64), to: (i64, i64), width: u32, colour: Rgb<u8>) {
    let (mut x, mut y) = from;
    let (dx, dy) = ((to.0 - x).abs(), -(to.1 - y).abs());
    let (sx, sy) = (if x < to.0 { 1 } else { -1 }, if y < to.1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        for w in 0..i64::from(width.max(1)) {
            put(img, x + w, y, colour);
            put(img, x, y + w, colour);
        }
        if (x, y) == to {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, colour: Rgb<u8>) {
    if (0..i64::from(img.width())).contains(&x) && (0..i64::from(img.height())).contains(&y) {
        img.put_pixel(x as u32, y as u32, colour);
    }
}

/// A value as a short tick label: two significant decimals below 10, none above.
pub fn tick_label(v: f64) -> String {
    if v.abs() >= 10.0 || v == v.trunc() {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// A plot panel: a pixel rectangle and the data ranges it shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Axes {
    /// Left, top, width, height of the plotting area, in pixels.
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
}

impl Axes {
    /// The pixel of data point `(u, v)`; `None` when either is not finite. Points outside
    /// the ranges land outside the area (and are clipped at the image's edge).
    pub fn pixel(&self, u: f64, v: f64) -> Option<(i64, i64)> {
        if !u.is_finite() || !v.is_finite() {
            return None;
        }
        let span = |(lo, hi): (f64, f64)| if hi > lo { hi - lo } else { 1.0 };
        let fx = (u - self.x_range.0) / span(self.x_range);
        let fy = (v - self.y_range.0) / span(self.y_range);
        let px = f64::from(self.x) + fx * f64::from(self.width.saturating_sub(1));
        let py =
            f64::from(self.y + self.height.saturating_sub(1)) - fy * f64::from(self.height.saturating_sub(1));
        // Far-off values are clamped before the cast so that they cannot wrap around.
        let clamp = |p: f64| p.round().clamp(-1.0e6, 1.0e6) as i64;
        Some((clamp(px), clamp(py)))
    }

    /// The frame, the title above it, a label under each of `x_ticks` (a grid line where it
    /// lies inside the range) and labels at both ends of the y range.
    pub fn draw_frame(&self, img: &mut RgbImage, title: &str, x_ticks: &[f64]) {
        let (l, t) = (i64::from(self.x), i64::from(self.y));
        let (r, b) = (l + i64::from(self.width) - 1, t + i64::from(self.height) - 1);
        for &u in x_ticks.iter().filter(|&&u| u > self.x_range.0 && u < self.x_range.1) {
            if let Some((px, _)) = self.pixel(u, self.y_range.0) {
                line(img, (px, t), (px, b), 1, GRID);
            }
        }
        line(img, (l, t), (r, t), 1, INK);
        line(img, (l, b), (r, b), 1, INK);
        line(img, (l, t), (l, b), 1, INK);
        line(img, (r, t), (r, b), 1, INK);
        text(img, self.x, self.y.saturating_sub(GLYPH + 4), title, INK);
        let below = self.y + self.height + 3;
        for &u in x_ticks {
            if let Some((px, _)) = self.pixel(u, self.y_range.0) {
                let label = tick_label(u);
                let half = text_width(&label) / 2;
                text(img, (px.max(0) as u32).saturating_sub(half), below, &label, INK);
            }
        }
        for v in [self.y_range.0, self.y_range.1] {
            if let Some((_, py)) = self.pixel(self.x_range.0, v) {
                let label = tick_label(v);
                let x = self.x.saturating_sub(text_width(&label) + 3);
                text(img, x, (py.max(0) as u32).saturating_sub(GLYPH / 2), &label, INK);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_corners_of_the_ranges_are_the_corners_of_the_area() {
        let axes = Axes { x: 10, y: 20, width: 101, height: 51, x_range: (0.0, 1.0), y_range: (-2.0, 3.0) };
        assert_eq!(axes.pixel(0.0, -2.0), Some((10, 70)));
        assert_eq!(axes.pixel(1.0, 3.0), Some((110, 20)));
        assert_eq!(axes.pixel(0.5, 0.5), Some((60, 45)));
        assert_eq!(axes.pixel(f64::NAN, 0.0), None);
        assert_eq!(axes.pixel(0.0, f64::INFINITY), None);
        // An empty range does not divide by zero; a huge value does not wrap around.
        let flat = Axes { y_range: (1.0, 1.0), ..axes };
        assert_eq!(flat.pixel(0.0, 1.0), Some((10, 70)));
        assert_eq!(axes.pixel(1e300, 0.0).map(|p| p.0), Some(1_000_000));
    }

    #[test]
    fn lines_include_both_ends_and_are_clipped() {
        let mut img = blank(20, 10);
        line(&mut img, (2, 3), (17, 8), 1, INK);
        assert_eq!(*img.get_pixel(2, 3), INK);
        assert_eq!(*img.get_pixel(17, 8), INK);
        line(&mut img, (-50, -50), (100, 100), 2, INK);
        assert_eq!(*img.get_pixel(5, 5), INK);
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick_label(0.0), "0");
        assert_eq!(tick_label(1.0), "1");
        assert_eq!(tick_label(0.126), "0.13");
        assert_eq!(tick_label(12.7), "13");
    }
}
