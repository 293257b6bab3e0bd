//! One observation in upstream's processed form from what a robot gives: per camera view
//! its frames `(frames, 3, H, W)` in `[0, 1]` (past and current; the future frame too for
//! training) or nothing when the camera is missing, the task text and the padded state.
//!
//! As upstream's data pipeline: every frame is resized with pad to `image_size`; the
//! vision tower sees each view's current frame (index 1) through the Qwen3-VL processor;
//! a missing view keeps its prompt tokens, masked, and reuses the previous view's pixels;
//! the Cosmos encoder sees every frame, a missing view's as ones (masked out of the
//! generation path and loss).

use burn::tensor::{Device, Tensor};

use super::image::resize_with_pad;
use super::model::{InputError, InternVlaA1, Observation};
use super::processor::process;
use super::prompt::{PromptError, PromptTokenizer};

#[derive(Debug, thiserror::Error)]
pub enum ObservationError {
    #[error("{0}")]
    Input(#[from] InputError),
    #[error("{0}")]
    Prompt(#[from] PromptError),
    #[error("view {view}: {message}")]
    View { view: usize, message: String },
}

/// The observation (its generation latents encoded by the model's Cosmos encoder when it
/// has one, zeros otherwise), and every view's frames after resize with pad
/// `(1, views, frames, 3, side, side)`, what the encoder read.
pub struct Observed {
    pub observation: Observation,
    pub frames: Tensor<6>,
}

/// One sample. `state` is `(state_dim)`, already padded and normalised.
pub fn observe(
    model: &InternVlaA1,
    tokenizer: &PromptTokenizer,
    views: &[Option<Tensor<4>>],
    task: &str,
    state: Tensor<1>,
    device: &Device,
) -> Result<Observed, ObservationError> {
    let backbone = &model.backbone;
    let side = backbone.processor.image_size;
    let view_error = |view: usize, message: String| ObservationError::View { view, message };
    let frames_per_view = views.iter().flatten().map(|f| f.dims()[0]).next().unwrap_or(0);
    if views.first().is_none_or(Option::is_none) {
        return Err(view_error(
            0,
            "the first view must be present (a missing view reuses the one before)".into(),
        ));
    }
    let mut padded_views = Vec::with_capacity(views.len());
    let mut pixel_values = Vec::with_capacity(views.len());
    let mut grids = Vec::with_capacity(views.len());
    let mut present = Vec::with_capacity(views.len());
    for (v, view) in views.iter().enumerate() {
        match view {
            Some(frames) => {
                let [t, c, h, w] = frames.dims();
                if t != frames_per_view || !(2..=3).contains(&t) || c != 3 || h == 0 || w == 0 {
                    return Err(view_error(
                        v,
                        format!("frames are ({t}, {c}, {h}, {w}); expected ({frames_per_view} of 2 or 3, 3, H, W)"),
                    ));
                }
                let padded = resize_with_pad(frames.clone(), side, side);
                let current = padded.clone().narrow(0, 1, 1).reshape([3, side, side]);
                let processed =
                    process(current, &backbone.vision, &backbone.processor).map_err(|m| view_error(v, m))?;
                pixel_values.push(processed.patches);
                grids.push(processed.grid);
                padded_views.push(padded);
                present.push(true);
            }
            None => {
                pixel_values.push(pixel_values.last().cloned().expect("view 0 is present"));
                grids.push(*grids.last().expect("view 0 is present"));
                padded_views.push(Tensor::ones([frames_per_view, 3, side, side], device));
                present.push(false);
            }
        }
    }
    let merge = backbone.vision.spatial_merge_size;
    let [_, gh, gw] = grids[0];
    let (lang_tokens, lang_masks) = tokenizer.prompt(backbone, &present, gh * gw / (merge * merge), task)?;
    let state_dim = state.dims()[0];
    let frames = Tensor::stack::<5>(padded_views, 0).unsqueeze::<6>();
    let gen_latents = match &model.cosmos {
        Some(_) => model.cosmos_latents(frames.clone())?,
        None => Tensor::zeros(
            [1, views.len(), frames_per_view, model.config.latent_dim, side / 8, side / 8],
            device,
        ),
    };
    let observation = Observation {
        pixel_values: Tensor::cat(pixel_values, 0),
        image_grids: grids,
        lang_tokens: vec![lang_tokens],
        lang_masks: vec![lang_masks],
        view_masks: vec![present],
        gen_latents,
        state: state.reshape([1, state_dim]),
    };
    Ok(Observed { observation, frames })
}
