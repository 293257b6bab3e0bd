//! Image resampling as upstream's preprocessing does it, one separable matrix per axis:
//! PyTorch's bilinear `F.interpolate` (the Cosmos input, LeRobot's resize with pad) and
//! its antialiased bicubic (torchvision's `resize`, which the Qwen3-VL processor uses).

use burn::tensor::{Device, Tensor, TensorData};

/// Applies the `(out, in)` resampling matrices along height and width of `(N, C, H, W)`.
fn resample(x: Tensor<4>, rows: Vec<f32>, out_h: usize, cols: Vec<f32>, out_w: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let device = x.device();
    let matrix = |values: Vec<f32>, out: usize, size_in: usize, device: &Device| {
        Tensor::<2>::from_data(TensorData::new(values, [out, size_in]), device).unsqueeze::<4>()
    };
    let x = x.matmul(matrix(cols, out_w, w, &device).swap_dims(2, 3));
    matrix(rows, out_h, h, &device).matmul(x)
}

/// PyTorch's `F.interpolate(mode="bilinear", align_corners=False)` without antialiasing:
/// source coordinate `(i + 0.5) · in / out − 0.5`, clamped at 0, two taps per axis.
pub fn resize_bilinear(x: Tensor<4>, out_h: usize, out_w: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if (h, w) == (out_h, out_w) {
        return x;
    }
    let weights = |size_in: usize, size_out: usize| {
        let mut m = vec![0f32; size_out * size_in];
        let ratio = size_in as f32 / size_out as f32;
        for i in 0..size_out {
            let src = ((i as f32 + 0.5) * ratio - 0.5).max(0.0);
            let i0 = (src as usize).min(size_in - 1);
            let i1 = (i0 + 1).min(size_in - 1);
            let frac = src - i0 as f32;
            m[i * size_in + i0] += 1.0 - frac;
            m[i * size_in + i1] += frac;
        }
        m
    };
    resample(x, weights(h, out_h), out_h, weights(w, out_w), out_w)
}

/// PIL's bicubic kernel (`a = −0.5`), which PyTorch's antialiased bicubic uses.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// PyTorch's `F.interpolate(mode="bicubic", align_corners=False, antialias=True)`: each
/// output pixel averages the inputs within `2 · max(scale, 1)` of its centre, weighted by
/// the bicubic kernel stretched by the downscaling factor and normalised.
pub fn resize_bicubic_antialiased(x: Tensor<4>, out_h: usize, out_w: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if (h, w) == (out_h, out_w) {
        return x;
    }
    let weights = |size_in: usize, size_out: usize| {
        let scale = size_in as f64 / size_out as f64;
        let support = 2.0 * scale.max(1.0);
        let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
        let mut m = vec![0f32; size_out * size_in];
        for i in 0..size_out {
            let centre = scale * (i as f64 + 0.5);
            let lo = ((centre - support + 0.5) as i64).max(0) as usize;
            let hi = ((centre + support + 0.5) as i64).min(size_in as i64) as usize;
            let taps: Vec<f64> = (lo..hi).map(|j| bicubic((j as f64 - centre + 0.5) * inv)).collect();
            let total: f64 = taps.iter().sum();
            for (j, t) in (lo..hi).zip(taps) {
                m[i * size_in + j] = if total != 0.0 { (t / total) as f32 } else { 0.0 };
            }
        }
        m
    };
    resample(x, weights(h, out_h), out_h, weights(w, out_w), out_w)
}

/// LeRobot's `resize_with_pad`: keep the aspect ratio, bilinear to fit `target_h × target_w`,
/// pad with zeros (the remainder split, the larger half after), clamp to `[0, 1]`.
pub fn resize_with_pad(x: Tensor<4>, target_h: usize, target_w: usize) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    if (h, w) == (target_h, target_w) {
        return x;
    }
    let scale = (target_h as f64 / h as f64).min(target_w as f64 / w as f64);
    let (new_h, new_w) = (round_half_even(h as f64 * scale), round_half_even(w as f64 * scale));
    let resized = resize_bilinear(x, new_h, new_w);
    let device = resized.device();
    let (top, left) = ((target_h - new_h) / 2, (target_w - new_w) / 2);
    let (bottom, right) = (target_h - new_h - top, target_w - new_w - left);
    let zeros = |hh: usize, ww: usize| Tensor::<4>::zeros([n, c, hh, ww], &device);
    let mut parts = vec![resized];
    if left > 0 {
        parts.insert(0, zeros(new_h, left));
    }
    if right > 0 {
        parts.push(zeros(new_h, right));
    }
    let mut rows = vec![Tensor::cat(parts, 3)];
    if top > 0 {
        rows.insert(0, zeros(top, target_w));
    }
    if bottom > 0 {
        rows.push(zeros(bottom, target_w));
    }
    Tensor::cat(rows, 2).clamp(0.0, 1.0)
}

/// Python's `round`: halves go to the even neighbour.
pub fn round_half_even(x: f64) -> usize {
    let r = x.round_ties_even();
    r.max(0.0) as usize
}
