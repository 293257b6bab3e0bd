//! What the model takes, and the checks that every batch fits it before any work (an
//! input that does not fit is refused by name; it never reaches a tensor shape check).

use burn::tensor::Tensor;

use super::model::InternVlaA1;

/// Inputs that do not fit the model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("the model config has no [backbone] section: it describes the stand-in, not InternVLA-A1")]
    NoBackbone,
    #[error("{name}: {message}")]
    Shape { name: &'static str, message: String },
}

pub(crate) fn shape_error(name: &'static str, message: String) -> InputError {
    InputError::Shape { name, message }
}

/// One batch of observations in upstream's processed form.
pub struct Observation {
    /// `(Σ patches, 3·T·P·P)`: every view's patches (the processor's output), views in order.
    pub pixel_values: Tensor<2>,
    /// Each image's patch grid `(t, h, w)`, `B × views` of them.
    pub image_grids: Vec<[usize; 3]>,
    /// `(B, L)` prompt ids: per view `vision_start, image × n, vision_end`, then the text.
    pub lang_tokens: Vec<Vec<i64>>,
    pub lang_masks: Vec<Vec<bool>>,
    /// `(B, views)`: the camera is present.
    pub view_masks: Vec<Vec<bool>>,
    /// `(B, views, frames, C, H, W)` Cosmos latents; frames 0 and 1 are observed, a third
    /// (the future frame) is the generation target.
    pub gen_latents: Tensor<6>,
    /// `(B, state_dim)`, padded.
    pub state: Tensor<2>,
}

impl InternVlaA1 {
    /// Checks every shape of `obs` against the model before any work.
    pub fn check_observation(&self, obs: &Observation) -> Result<(), InputError> {
        let b = obs.lang_tokens.len();
        let c = &self.config;
        let v = &self.backbone.vision;
        if b == 0 {
            return Err(shape_error("lang_tokens", "the batch is empty".into()));
        }
        let len = obs.lang_tokens[0].len();
        if obs.lang_tokens.iter().any(|row| row.len() != len)
            || obs.lang_masks.len() != b
            || obs.lang_masks.iter().any(|row| row.len() != len)
        {
            return Err(shape_error(
                "lang_masks",
                format!("lang_tokens and lang_masks must both be ({b}, {len})"),
            ));
        }
        if let Some(bad) = obs.lang_tokens.iter().flatten().find(|&&t| t < 0 || t as usize >= c.vocab_size) {
            return Err(shape_error(
                "lang_tokens",
                format!("token id {bad} is outside the vocabulary of {}", c.vocab_size),
            ));
        }
        let views = obs.view_masks.first().map_or(0, Vec::len);
        if obs.view_masks.len() != b || views == 0 || obs.view_masks.iter().any(|row| row.len() != views) {
            return Err(shape_error("img_masks", format!("must be (B = {b}, views ≥ 1)")));
        }
        if obs.image_grids.len() != b * views {
            return Err(shape_error(
                "image_grid_thw",
                format!("{} grids for {b} samples × {views} views", obs.image_grids.len()),
            ));
        }
        let merge = v.spatial_merge_size;
        if let Some(g) = obs
            .image_grids
            .iter()
            .find(|g| g[0] == 0 || g[1] % merge != 0 || g[2] % merge != 0 || g[1] == 0 || g[2] == 0)
        {
            return Err(shape_error(
                "image_grid_thw",
                format!("grid {g:?}: h and w must be positive multiples of {merge}"),
            ));
        }
        let patches: usize = obs.image_grids.iter().map(|g| g[0] * g[1] * g[2]).sum();
        let [rows, width] = obs.pixel_values.dims();
        if rows != patches || width != v.patch_values() {
            return Err(shape_error(
                "pixel_values",
                format!("is ({rows}, {width}); the grids need ({patches}, {})", v.patch_values()),
            ));
        }
        let image_tokens: usize = obs.image_grids.iter().map(|g| g[0] * g[1] * g[2] / (merge * merge)).sum();
        let in_prompt =
            obs.lang_tokens.iter().flatten().filter(|&&t| t == self.backbone.image_token_id as i64).count();
        if image_tokens != in_prompt {
            return Err(shape_error(
                "lang_tokens",
                format!("{in_prompt} image tokens, but the image grids give {image_tokens} merged patches"),
            ));
        }
        let [lb, lv, frames, channels, h, w] = obs.gen_latents.dims();
        let s = self.backbone.scale_factor;
        if lb != b
            || lv != views
            || frames < 2
            || channels != c.latent_dim
            || h % s != 0
            || w % s != 0
            || h == 0
            || w == 0
        {
            return Err(shape_error(
                "gen_latents",
                format!(
                    "is ({lb}, {lv}, {frames}, {channels}, {h}, {w}); expected ({b}, {views}, 2 or 3, {}, H, W) with H, W multiples of {s}",
                    c.latent_dim
                ),
            ));
        }
        let [sb, sd] = obs.state.dims();
        if sb != b || sd != c.state_dim {
            return Err(shape_error("state", format!("is ({sb}, {sd}); expected ({b}, {})", c.state_dim)));
        }
        Ok(())
    }

    pub(crate) fn check_chunk(&self, name: &'static str, x: &Tensor<3>, b: usize) -> Result<(), InputError> {
        let expected = [b, self.config.chunk_size, self.config.action_dim];
        if x.dims() != expected {
            return Err(shape_error(name, format!("is {:?}; expected {expected:?}", x.dims())));
        }
        Ok(())
    }
}
