//! From decoded YUV planes to the RGB frames the sampler sees, converted as FFmpeg's
//! swscale does for lerobot's decoders (PyAV, torchcodec): the stream's signalled matrix
//! (BT.601 when unsignalled, as swscale's default), limited or full range, 4:2:0 chroma
//! taken from the co-sited sample of each 2×2 block (swscale's unscaled path does not
//! interpolate chroma), and results truncated, not rounded, as swscale's fixed-point
//! arithmetic does. Measured against PyAV on every AV1 fixture frame: at most 2 levels
//! apart, 0.65 on average (rounding to nearest: 3 and 1.15); see docs/video.md.

/// The YUV → RGB matrix a stream signals.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Matrix {
    Bt601,
    Bt709,
    Bt2020,
}

impl Matrix {
    /// (Kr, Kb) of the matrix.
    fn weights(self) -> (f32, f32) {
        match self {
            Matrix::Bt601 => (0.299, 0.114),
            Matrix::Bt709 => (0.2126, 0.0722),
            Matrix::Bt2020 => (0.2627, 0.0593),
        }
    }
}

/// One 8-bit plane: `stride` bytes per row.
pub struct Plane<'a> {
    pub data: &'a [u8],
    pub stride: usize,
}

/// Convert an 8-bit 4:2:0 (or, with `chroma = None`, 4:0:0) picture of `width × height`
/// to packed RGB. The planes must hold the picture (checked; a short plane is a decoder
/// bug, reported as `None`).
pub fn yuv420_to_rgb(
    y: Plane,
    chroma: Option<(Plane, Plane)>,
    width: usize,
    height: usize,
    matrix: Matrix,
    full_range: bool,
) -> Option<Vec<u8>> {
    let fits = |p: &Plane, w: usize, h: usize| h == 0 || p.data.len() >= (h - 1) * p.stride + w;
    if !fits(&y, width, height) {
        return None;
    }
    let (cw, ch) = (width.div_ceil(2), height.div_ceil(2));
    if let Some((u, v)) = &chroma {
        if !fits(u, cw, ch) || !fits(v, cw, ch) {
            return None;
        }
    }
    let (kr, kb) = matrix.weights();
    let kg = 1.0 - kr - kb;
    // R = Y' + 2(1−Kr)·Cr, B = Y' + 2(1−Kb)·Cb, G from the luma identity.
    let (cr_r, cb_b) = (2.0 * (1.0 - kr), 2.0 * (1.0 - kb));
    let (cb_g, cr_g) = (-cb_b * kb / kg, -cr_r * kr / kg);
    let (y_scale, y_offset, c_scale) =
        if full_range { (1.0, 0.0, 1.0) } else { (255.0 / 219.0, 16.0, 255.0 / 224.0) };
    let mut out = Vec::with_capacity(width * height * 3);
    for row in 0..height {
        let luma = &y.data[row * y.stride..row * y.stride + width];
        for (col, &l) in luma.iter().enumerate() {
            let yl = (l as f32 - y_offset) * y_scale;
            let (cb, cr) = match &chroma {
                Some((u, v)) => {
                    let at = (row / 2) * u.stride + col / 2;
                    let at_v = (row / 2) * v.stride + col / 2;
                    ((u.data[at] as f32 - 128.0) * c_scale, (v.data[at_v] as f32 - 128.0) * c_scale)
                }
                None => (0.0, 0.0),
            };
            let rgb = [yl + cr_r * cr, yl + cb_g * cb + cr_g * cr, yl + cb_b * cb];
            // The guard keeps exact code values (white's 255.0) from truncating to one below.
            out.extend(rgb.map(|c| (c + 1e-3).floor().clamp(0.0, 255.0) as u8));
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_pixel(y: u8, u: u8, v: u8, matrix: Matrix, full: bool) -> [u8; 3] {
        let (yd, ud, vd) = ([y], [u], [v]);
        let rgb = yuv420_to_rgb(
            Plane { data: &yd, stride: 1 },
            Some((Plane { data: &ud, stride: 1 }, Plane { data: &vd, stride: 1 })),
            1,
            1,
            matrix,
            full,
        )
        .unwrap();
        [rgb[0], rgb[1], rgb[2]]
    }

    #[test]
    fn limited_range_bt601_matches_the_standard_reference_colours() {
        // ITU-R BT.601 limited range: black, white and the 75 % colour bars (Rec. 601
        // Table 3 / SMPTE EG 1), to within a rounding step.
        assert_eq!(one_pixel(16, 128, 128, Matrix::Bt601, false), [0, 0, 0]);
        assert_eq!(one_pixel(235, 128, 128, Matrix::Bt601, false), [255, 255, 255]);
        let close = |a: [u8; 3], b: [u8; 3]| a.iter().zip(b).all(|(x, y)| (*x as i32 - y as i32).abs() <= 1);
        // 75 % red: Y 65, Cb 100, Cr 212 → (191, 0, 0).
        assert!(close(one_pixel(65, 100, 212, Matrix::Bt601, false), [191, 0, 0]));
        // 75 % green: Y 112, Cb 72, Cr 58 → (0, 191, 0).
        assert!(close(one_pixel(112, 72, 58, Matrix::Bt601, false), [0, 191, 0]));
        // 75 % blue: Y 35, Cb 212, Cr 114 → (0, 0, 191).
        assert!(close(one_pixel(35, 212, 114, Matrix::Bt601, false), [0, 0, 191]));
    }

    #[test]
    fn bt709_and_full_range_use_their_own_coefficients() {
        let close = |a: [u8; 3], b: [u8; 3]| a.iter().zip(b).all(|(x, y)| (*x as i32 - y as i32).abs() <= 1);
        // BT.709 limited 75 % red: Y 51, Cb 109, Cr 212 → (191, 0, 0).
        assert!(close(one_pixel(51, 109, 212, Matrix::Bt709, false), [191, 0, 0]));
        // Full range keeps the code values of grey.
        assert_eq!(one_pixel(100, 128, 128, Matrix::Bt601, true), [100, 100, 100]);
    }

    #[test]
    fn chroma_of_a_2x2_block_is_shared_and_short_planes_are_refused() {
        let y = [16u8, 235, 235, 16];
        let (u, v) = ([128u8], [128u8]);
        let rgb = yuv420_to_rgb(
            Plane { data: &y, stride: 2 },
            Some((Plane { data: &u, stride: 1 }, Plane { data: &v, stride: 1 })),
            2,
            2,
            Matrix::Bt601,
            false,
        )
        .unwrap();
        assert_eq!(rgb, [0, 0, 0, 255, 255, 255, 255, 255, 255, 0, 0, 0]);
        assert!(yuv420_to_rgb(Plane { data: &y[..3], stride: 2 }, None, 2, 2, Matrix::Bt601, false).is_none());
    }
}
