//! The sizes of the real architecture that the stand-in presets do not have: the Qwen3-VL
//! vision tower, interleaved M-RoPE, the special tokens of the prompt layout and the
//! generation path's convolutions. Upstream hard-codes them in code (its checkpoint
//! config holds only variant names), so they live in the model TOML's `[backbone]`.

use serde::{Deserialize, Serialize};

use crate::config::{at_most, ModelConfig, MAX_BASE_PARAMS, MAX_LAYERS, MAX_SIZE};

/// Qwen3-VL's vision tower (`Qwen3VLVisionModel`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    /// Transformer blocks (24 for InternVLA-A1-3B).
    pub depth: usize,
    /// Block width (1024).
    pub hidden: usize,
    /// MLP width (4096).
    pub mlp: usize,
    /// Attention heads (16).
    pub num_heads: usize,
    /// Pixels per patch side (16).
    pub patch_size: usize,
    /// Frames per patch (2; a still image is repeated).
    pub temporal_patch_size: usize,
    /// Patches merged per side into one language token (2).
    pub spatial_merge_size: usize,
    /// Learned position embeddings, a square grid interpolated to each image (2304).
    pub num_position_embeddings: usize,
    /// Blocks whose output feeds a deepstack merger ([5, 11, 17]); computed, unused.
    pub deepstack_layers: Vec<usize>,
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden / self.num_heads
    }

    /// Values of one flattened patch: channels × frames × pixels.
    pub fn patch_values(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// The learned position grid's side.
    pub fn position_grid(&self) -> usize {
        (self.num_position_embeddings as f64).sqrt().round() as usize
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    pub vision: VisionConfig,
    /// Rotary base of the three text paths (5 000 000).
    pub rope_theta: f64,
    /// Interleaved M-RoPE: rotary frequencies given to time, height and width
    /// ([24, 20, 20]; they sum to head_dim / 2).
    pub mrope_section: [usize; 3],
    pub image_token_id: u32,
    pub video_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
    /// Stride of the generation path's down- and up-sampling convolutions (8).
    pub scale_factor: usize,
    /// Weight of the generation loss (`lambda_gen`, 0.01).
    pub gen_loss_weight: f64,
    /// Upstream's image preprocessing (resize with pad, the Qwen3-VL processor).
    #[serde(default)]
    pub processor: super::processor::ProcessorConfig,
    /// The Cosmos image tokenizer's encoder; without it, generation latents are an input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cosmos: Option<super::cosmos::CosmosConfig>,
}

impl BackboneConfig {
    /// `(field, message)` for the first size that cannot build the architecture.
    pub fn validate(&self, model: &ModelConfig) -> Result<(), (&'static str, String)> {
        let v = &self.vision;
        let sizes = [
            ("backbone.vision.depth", v.depth),
            ("backbone.vision.hidden", v.hidden),
            ("backbone.vision.mlp", v.mlp),
            ("backbone.vision.num_heads", v.num_heads),
            ("backbone.vision.patch_size", v.patch_size),
            ("backbone.vision.temporal_patch_size", v.temporal_patch_size),
            ("backbone.vision.spatial_merge_size", v.spatial_merge_size),
            ("backbone.vision.num_position_embeddings", v.num_position_embeddings),
            ("backbone.scale_factor", self.scale_factor),
        ];
        if let Some((field, _)) = sizes.iter().find(|(_, n)| *n == 0) {
            return Err((field, "must be at least 1".into()));
        }
        at_most("backbone.vision.depth", v.depth, MAX_LAYERS)?;
        for (field, n) in sizes {
            at_most(field, n, MAX_SIZE)?;
        }
        for &n in &self.mrope_section {
            at_most("backbone.mrope_section", n, MAX_SIZE)?;
        }
        let tower = v.depth * (4 * v.hidden * v.hidden + 2 * v.hidden * v.mlp);
        if tower > MAX_BASE_PARAMS {
            return Err(("backbone.vision.depth", format!("the vision tower would hold {tower} weights")));
        }
        if !v.hidden.is_multiple_of(v.num_heads) || !v.head_dim().is_multiple_of(4) {
            return Err((
                "backbone.vision.num_heads",
                format!("hidden / num_heads must be a multiple of 4 (2-D rotary), got {}", v.hidden),
            ));
        }
        let side = v.position_grid();
        if side * side != v.num_position_embeddings {
            return Err(("backbone.vision.num_position_embeddings", "must be a perfect square".into()));
        }
        if let Some(&bad) = v.deepstack_layers.iter().find(|&&l| l >= v.depth) {
            return Err((
                "backbone.vision.deepstack_layers",
                format!("{bad} is not below depth {}", v.depth),
            ));
        }
        if self.mrope_section.iter().sum::<usize>() * 2 != model.head_dim {
            return Err((
                "backbone.mrope_section",
                format!("must sum to head_dim / 2 = {}", model.head_dim / 2),
            ));
        }
        if !(self.rope_theta.is_finite() && self.rope_theta > 1.0) {
            return Err(("backbone.rope_theta", format!("{} must be finite and above 1", self.rope_theta)));
        }
        if !(self.gen_loss_weight.is_finite() && self.gen_loss_weight >= 0.0) {
            return Err(("backbone.gen_loss_weight", "must be finite and non-negative".into()));
        }
        let tokens = [
            ("backbone.image_token_id", self.image_token_id),
            ("backbone.video_token_id", self.video_token_id),
            ("backbone.vision_start_token_id", self.vision_start_token_id),
            ("backbone.vision_end_token_id", self.vision_end_token_id),
        ];
        if let Some((field, id)) = tokens.iter().find(|(_, id)| *id as usize >= model.vocab_size) {
            return Err((field, format!("{id} is not below vocab_size {}", model.vocab_size)));
        }
        if !model.act.hidden.is_multiple_of(2) {
            return Err(("act.hidden", "must be even (sinusoidal time embedding)".into()));
        }
        self.processor.validate()?;
        if let Some(cosmos) = &self.cosmos {
            cosmos.validate(model.latent_dim)?;
        }
        if model.gen.hidden != model.act.hidden {
            return Err(("gen.hidden", "the generation and action experts share one width upstream".into()));
        }
        Ok(())
    }
}
