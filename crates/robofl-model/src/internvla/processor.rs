//! The Qwen3-VL image processor as upstream's data pipeline runs it on each camera frame:
//! LeRobot's resize with pad to `image_size` (224), then the processor's smart resize
//! (sides to multiples of `patch · merge`, area within `[min_pixels, max_pixels]`),
//! antialiased bicubic resampling, `(x − mean) / std`, the still image repeated over the
//! temporal patch, and patches laid out block by block (merge block row and column, row
//! and column in the block), each flattened as (channel, frame, row, column).

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use super::config::VisionConfig;
use super::image::{resize_bicubic_antialiased, resize_with_pad, round_half_even};

/// Upstream's preprocessing sizes (Qwen3-VL-2B's processor and LeRobot's transform).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessorConfig {
    /// Resize-with-pad target side (224).
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    /// Smallest area after smart resize (65 536 = 256²).
    #[serde(default = "default_min_pixels")]
    pub min_pixels: usize,
    /// Largest area after smart resize (16 777 216 = 4096²).
    #[serde(default = "default_max_pixels")]
    pub max_pixels: usize,
    #[serde(default = "default_half")]
    pub image_mean: [f32; 3],
    #[serde(default = "default_half")]
    pub image_std: [f32; 3],
}

fn default_image_size() -> usize {
    224
}
fn default_min_pixels() -> usize {
    65_536
}
fn default_max_pixels() -> usize {
    16_777_216
}
fn default_half() -> [f32; 3] {
    [0.5; 3]
}

impl Default for ProcessorConfig {
    fn default() -> Self {
        ProcessorConfig {
            image_size: default_image_size(),
            min_pixels: default_min_pixels(),
            max_pixels: default_max_pixels(),
            image_mean: default_half(),
            image_std: default_half(),
        }
    }
}

impl ProcessorConfig {
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.image_size == 0 {
            return Err(("backbone.processor.image_size", "must be at least 1".into()));
        }
        crate::config::at_most(
            "backbone.processor.image_size",
            self.image_size,
            crate::config::MAX_IMAGE_SIZE,
        )?;
        let most_pixels = crate::config::MAX_IMAGE_SIZE * crate::config::MAX_IMAGE_SIZE;
        crate::config::at_most("backbone.processor.max_pixels", self.max_pixels, most_pixels)?;
        if self.min_pixels == 0 || self.min_pixels > self.max_pixels {
            return Err((
                "backbone.processor.min_pixels",
                "must be at least 1 and at most max_pixels".into(),
            ));
        }
        if let Some(s) = self.image_std.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(("backbone.processor.image_std", format!("{s} must be finite and positive")));
        }
        if self.image_mean.iter().any(|m| !m.is_finite()) {
            return Err(("backbone.processor.image_mean", "must be finite".into()));
        }
        Ok(())
    }
}

/// Qwen2-VL's `smart_resize`: the processed height and width of an `h × w` image.
pub fn smart_resize(
    h: usize,
    w: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> (usize, usize) {
    let (hf, wf, f) = (h as f64, w as f64, factor as f64);
    let mut h_bar = round_half_even(hf / f) * factor;
    let mut w_bar = round_half_even(wf / f) * factor;
    if h_bar * w_bar > max_pixels {
        let beta = (hf * wf / max_pixels as f64).sqrt();
        h_bar = factor.max(((hf / beta / f).floor() as usize) * factor);
        w_bar = factor.max(((wf / beta / f).floor() as usize) * factor);
    } else if h_bar * w_bar < min_pixels {
        let beta = (min_pixels as f64 / (hf * wf)).sqrt();
        h_bar = ((hf * beta / f).ceil() as usize) * factor;
        w_bar = ((wf * beta / f).ceil() as usize) * factor;
    }
    (h_bar, w_bar)
}

/// Pixel patches `(t · h · w, 3 · T · P · P)` and the patch grid `(t, h, w)` of one camera
/// frame `(3, H, W)` with values in `[0, 1]`; also the frame after resize with pad, which
/// upstream's Cosmos path reads.
pub struct ProcessedImage {
    pub patches: Tensor<2>,
    pub grid: [usize; 3],
    pub padded: Tensor<3>,
}

pub fn process(
    frame: Tensor<3>,
    vision: &VisionConfig,
    config: &ProcessorConfig,
) -> Result<ProcessedImage, String> {
    let [c, h, w] = frame.dims();
    if c != 3 || h == 0 || w == 0 {
        return Err(format!("a camera frame must be (3, H, W), got ({c}, {h}, {w})"));
    }
    let side = config.image_size;
    let padded = resize_with_pad(frame.unsqueeze::<4>(), side, side);
    let (p, t, m) = (vision.patch_size, vision.temporal_patch_size, vision.spatial_merge_size);
    let (rh, rw) = smart_resize(side, side, p * m, config.min_pixels, config.max_pixels);
    let resized = resize_bicubic_antialiased(padded.clone(), rh, rw);
    let device = resized.device();
    let mean = Tensor::<1>::from_floats(config.image_mean, &device).reshape([1, 3, 1, 1]);
    let std = Tensor::<1>::from_floats(config.image_std, &device).reshape([1, 3, 1, 1]);
    let normed = (resized - mean) / std;
    let (gh, gw) = (rh / p, rw / p);
    // (C, H, W) → (C, T, gh/m, m, P, gw/m, m, P) with the frame repeated over T
    let frames = normed.reshape([1, 3, rh, rw]).repeat_dim(0, t).swap_dims(0, 1);
    let blocks = frames.reshape([3, t, gh / m, m, p, gw / m, m, p]);
    // → (gh/m, gw/m, m, m, C, T, P, P)
    let patches = blocks.permute([2, 5, 3, 6, 0, 1, 4, 7]).reshape([gh * gw, 3 * t * p * p]);
    Ok(ProcessedImage { patches, grid: [1, gh, gw], padded: padded.reshape([3, side, side]) })
}
