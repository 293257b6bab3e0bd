//! Model configuration: plain data, loaded from TOML. Two presets are embedded
//! (`configs/models/*.toml`): `tiny` and `internvla-a1-3b`.

use std::path::Path;

use robofl_adapters::{AdapterKind, AdapterKindError, LoraConfig, ModulePath, PathKind, Projection};
use robofl_data::{suite::View, FrameSpec};
use serde::{Deserialize, Serialize};

/// Width of one path (paper, "Three-Path World-Action Architecture").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathDims {
    pub hidden: usize,
    pub mlp: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub name: String,
    pub num_layers: usize,
    /// Query heads (shared by the three paths' joint attention).
    pub num_heads: usize,
    /// Key/value heads (grouped-query attention).
    pub num_kv_heads: usize,
    pub head_dim: usize,
    pub rms_eps: f64,
    /// Understanding path U.
    pub und: PathDims,
    /// Generation path G.
    pub gen: PathDims,
    /// Action path A.
    pub act: PathDims,
    pub vocab_size: usize,
    pub max_instruction_tokens: usize,
    pub image_size: usize,
    pub patch_size: usize,
    /// Camera of each view slot; `"masked"` marks a masked slot.
    pub views: Vec<String>,
    /// The frozen image tokenizer's latent grid per view (g × g latents).
    pub latent_grid: usize,
    pub latent_dim: usize,
    /// Robot state padded to this width.
    pub state_dim: usize,
    /// Actions padded to this width.
    pub action_dim: usize,
    /// Predicted chunk length H.
    pub chunk_size: usize,
    /// History stride of the generation path (past / current / future frame).
    pub history_stride: usize,
    /// Explicit Euler steps of the flow-matching sampler.
    pub inference_steps: usize,
    /// The real InternVLA-A1 architecture's own sizes (vision tower, M-RoPE, special
    /// tokens, generation-path convolutions); absent for the stand-in presets.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone: Option<crate::internvla::BackboneConfig>,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: {source}")]
    Io { file: String, source: std::io::Error },
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{file}: field '{field}': {message}")]
    Invalid { file: String, field: &'static str, message: String },
    #[error("unknown model preset '{0}' (known: tiny, internvla-a1-3b)")]
    UnknownPreset(String),
}

const TINY: &str = include_str!("../../../configs/models/tiny.toml");
const INTERNVLA_A1_3B: &str = include_str!("../../../configs/models/internvla-a1-3b.toml");

/// Prefixes of the shared action head: trainable on clients, exchanged whole.
pub const ACTION_HEAD: [&str; 4] =
    ["action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out"];

/// The largest value a model file may give one width, length or count: far above every
/// preset (InternVLA-A1-3B's widest size, its understanding MLP, is 6,144), and small
/// enough that the products the checks form cannot overflow.
pub const MAX_SIZE: usize = 1 << 20;
/// Side of the model's square images, in pixels.
pub const MAX_IMAGE_SIZE: usize = 1 << 14;
/// Layers of the transformer (and of the vision tower).
pub const MAX_LAYERS: usize = 1_024;
/// View slots.
pub const MAX_VIEWS: usize = 64;
/// Vocabulary (Qwen3-VL's is 151,936).
pub const MAX_VOCAB: usize = 1 << 24;
/// Euler steps of one sampled chunk.
pub const MAX_INFERENCE_STEPS: usize = 10_000;
/// Tokens of one sample over the three paths (InternVLA-A1-3B: 1,863; tiny: 61).
pub const MAX_SAMPLE_TOKENS: usize = 1 << 16;
/// Weights of the base (InternVLA-A1-3B: ≈ 3 B).
pub const MAX_BASE_PARAMS: usize = 20_000_000_000;

/// `Err((field, message))` if `value` is above `max`.
pub(crate) fn at_most(field: &'static str, value: usize, max: usize) -> Result<(), (&'static str, String)> {
    if value > max {
        Err((field, format!("{value} is more than {max}, the most a model accepts")))
    } else {
        Ok(())
    }
}

/// One adaptable projection: its module path and shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AdaptedModule {
    pub path: ModulePath,
    pub d_in: usize,
    pub d_out: usize,
}

impl ModelConfig {
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let text = match name {
            "tiny" => TINY,
            "internvla-a1-3b" => INTERNVLA_A1_3B,
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        };
        Self::parse(text, &format!("preset {name}"))
    }

    /// A preset name or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, ConfigError> {
        if Path::new(name_or_path).exists() {
            let text = std::fs::read_to_string(name_or_path)
                .map_err(|source| ConfigError::Io { file: name_or_path.to_string(), source })?;
            Self::parse(&text, name_or_path)
        } else {
            Self::preset(name_or_path)
        }
    }

    pub fn parse(text: &str, file: &str) -> Result<Self, ConfigError> {
        let c: ModelConfig = robofl_data::toml_file::from_str(text)
            .map_err(|message| ConfigError::Parse { file: file.to_string(), message })?;
        c.validate(file)?;
        Ok(c)
    }

    fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let bad =
            |field, message: String| Err(ConfigError::Invalid { file: file.to_string(), field, message });
        let sizes: [(&'static str, usize); 16] = [
            ("num_layers", self.num_layers),
            ("num_heads", self.num_heads),
            ("head_dim", self.head_dim),
            ("und.hidden", self.und.hidden),
            ("und.mlp", self.und.mlp),
            ("gen.hidden", self.gen.hidden),
            ("gen.mlp", self.gen.mlp),
            ("act.hidden", self.act.hidden),
            ("act.mlp", self.act.mlp),
            ("max_instruction_tokens", self.max_instruction_tokens),
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("latent_dim", self.latent_dim),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("history_stride", self.history_stride),
        ];
        if let Some((field, _)) = sizes.iter().find(|(_, v)| *v == 0) {
            return bad(field, "must be at least 1".into());
        }
        self.check_bounds(&sizes).or_else(|(field, message)| bad(field, message))?;
        if !(self.rms_eps.is_finite() && self.rms_eps > 0.0) {
            return bad("rms_eps", format!("{} must be finite and greater than 0", self.rms_eps));
        }
        if self.num_kv_heads == 0 || !self.num_heads.is_multiple_of(self.num_kv_heads) {
            return bad("num_kv_heads", format!("must divide num_heads = {}", self.num_heads));
        }
        if !self.image_size.is_multiple_of(self.patch_size) {
            return bad("patch_size", format!("must divide image_size = {}", self.image_size));
        }
        if !self.image_size.is_multiple_of(self.latent_grid * 4) {
            return bad(
                "latent_grid",
                format!("4 × latent_grid must divide image_size = {}", self.image_size),
            );
        }
        if self.views.is_empty() {
            return bad("views", "needs at least one view slot".into());
        }
        if self.chunk_size == 0 || self.inference_steps == 0 {
            return bad("chunk_size", "chunk_size and inference_steps must be at least 1".into());
        }
        if self.vocab_size < 2 {
            return bad("vocab_size", "needs padding plus one word".into());
        }
        if let Some(backbone) = &self.backbone {
            backbone.validate(self).map_err(|(field, message)| ConfigError::Invalid {
                file: file.to_string(),
                field,
                message,
            })?;
        }
        Ok(())
    }

    /// Upper bounds, checked before anything multiplies sizes: first each size alone, then
    /// the tokens of one sample, then the base's weights (what a model of this file would
    /// allocate).
    fn check_bounds(&self, sizes: &[(&'static str, usize)]) -> Result<(), (&'static str, String)> {
        at_most("num_layers", self.num_layers, MAX_LAYERS)?;
        for &(field, value) in sizes {
            at_most(field, value, MAX_SIZE)?;
        }
        at_most("num_kv_heads", self.num_kv_heads, MAX_SIZE)?;
        if self.num_heads * self.head_dim > MAX_SIZE {
            return Err(("head_dim", format!("num_heads × head_dim is more than {MAX_SIZE}")));
        }
        at_most("image_size", self.image_size, MAX_IMAGE_SIZE)?;
        at_most("latent_grid", self.latent_grid, MAX_SIZE)?;
        at_most("chunk_size", self.chunk_size, MAX_SIZE)?;
        at_most("views", self.views.len(), MAX_VIEWS)?;
        at_most("vocab_size", self.vocab_size, MAX_VOCAB)?;
        at_most("inference_steps", self.inference_steps, MAX_INFERENCE_STEPS)?;
        let tokens = self.und_tokens() + self.gen_tokens() + 1 + self.chunk_size;
        if tokens > MAX_SAMPLE_TOKENS {
            return Err((
                "image_size",
                format!(
                    "one sample would hold {tokens} tokens (instruction, patches, latents, state and \
                     actions), more than {MAX_SAMPLE_TOKENS}"
                ),
            ));
        }
        let params = self.base_params();
        if params > MAX_BASE_PARAMS {
            return Err((
                "num_layers",
                format!("the base would hold {params} weights, more than {MAX_BASE_PARAMS}"),
            ));
        }
        Ok(())
    }

    pub fn path_dims(&self, path: PathKind) -> PathDims {
        match path {
            PathKind::Und => self.und,
            PathKind::Gen => self.gen,
            PathKind::Act => self.act,
        }
    }

    /// `(d_in, d_out)` of `projection` in `path`: the one table of projection shapes that
    /// both the model's layers and the accounting read.
    pub fn projection_shape(&self, path: PathKind, projection: Projection) -> (usize, usize) {
        let d = self.path_dims(path);
        let q = self.num_heads * self.head_dim;
        let kv = self.num_kv_heads * self.head_dim;
        match projection {
            Projection::Q => (d.hidden, q),
            Projection::K | Projection::V => (d.hidden, kv),
            Projection::O => (q, d.hidden),
            Projection::Gate | Projection::Up => (d.hidden, d.mlp),
            Projection::Down => (d.mlp, d.hidden),
        }
    }

    pub fn patches_per_view(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }

    pub fn latents_per_view(&self) -> usize {
        self.latent_grid * self.latent_grid
    }

    pub fn num_views(&self) -> usize {
        self.views.len()
    }

    /// Tokens of the understanding path: instruction, then the patches of each view.
    pub fn und_tokens(&self) -> usize {
        self.max_instruction_tokens + self.num_views() * self.patches_per_view()
    }

    /// Tokens of the generation path: past and current frame latents of each view.
    pub fn gen_tokens(&self) -> usize {
        2 * self.num_views() * self.latents_per_view()
    }

    /// Every adaptable projection in module-path order: q/k/v/o and gate/up/down of each
    /// path of each layer, then the state projection.
    pub fn adapted_modules(&self) -> Vec<AdaptedModule> {
        let mut out = Vec::new();
        for layer in 0..self.num_layers {
            for path in PathKind::ALL {
                for projection in Projection::ALL {
                    let (d_in, d_out) = self.projection_shape(path, projection);
                    out.push(AdaptedModule { path: ModulePath::layer(layer, path, projection), d_in, d_out });
                }
            }
        }
        out.push(AdaptedModule { path: ModulePath::StateProj, d_in: self.state_dim, d_out: self.act.hidden });
        out
    }

    /// The smallest `min(d_in, d_out)` over the adapted modules: the largest useful rank.
    pub fn narrowest_adapted_width(&self) -> usize {
        self.adapted_modules().iter().map(|m| m.d_in.min(m.d_out)).min().unwrap_or(0)
    }

    /// Width of the sample-level task evidence this model hands routers that read it (the
    /// pooled understanding-path input, [`crate::model::task_evidence`]); `None` for the
    /// InternVLA backbone, whose forward provides none.
    pub fn task_evidence_width(&self) -> Option<usize> {
        self.backbone.is_none().then_some(self.und.hidden)
    }

    /// Whether adapters of `kind` can be attached to this model: LoRA ranks within its
    /// widths, a valid expert bank, and routers that read only evidence it provides.
    pub fn check_adapter_kind(&self, kind: &AdapterKind) -> Result<(), AdapterKindError> {
        kind.check(self.narrowest_adapted_width())?;
        kind.check_router_context(self.task_evidence_width())
    }

    /// Parameters of the shared action head (weights and biases).
    pub fn action_head_params(&self) -> usize {
        let (a, w) = (self.action_dim, self.act.hidden);
        (a * w + w) + (w * a + a) + (2 * w * w + w) + (w * w + w)
    }

    /// Every base weight (frozen during adaptation), counted from the shapes alone so the
    /// 3B preset needs no allocation.
    pub fn base_params(&self) -> usize {
        let (du, dg, da) = (self.und.hidden, self.gen.hidden, self.act.hidden);
        let patch = 3 * self.patch_size * self.patch_size;
        let embeddings = self.vocab_size * du
            + (patch * du + du)
            + self.und_tokens() * du
            + (self.latent_dim * dg + dg)
            + self.gen_tokens() * dg;
        let projections: usize = self
            .adapted_modules()
            .iter()
            .map(|m| m.d_in * m.d_out + if m.path == ModulePath::StateProj { m.d_out } else { 0 })
            .sum();
        let norms = self.num_layers * 2 * (du + dg + da) + dg + da;
        let gen_head = dg * self.latent_dim + self.latent_dim;
        embeddings + projections + norms + gen_head + self.action_head_params()
    }

    /// Parameters of one router row set over the adapted modules: `Σ_m d_in` per expert.
    pub fn router_params_per_expert(&self) -> usize {
        self.adapted_modules().iter().map(|m| m.d_in).sum()
    }

    /// Trainable client parameters with one adapter of `lora` on every adapted module plus
    /// the shared action head.
    pub fn lora_client_params(&self, lora: &LoraConfig) -> usize {
        self.adapted_modules().iter().map(|m| lora.num_params(m.d_in, m.d_out)).sum::<usize>()
            + self.action_head_params()
    }

    /// The layout of the model's frames on the built-in suite. Fails for views the suite
    /// does not render.
    /// The frame layout for recorded data (a LeRobot dataset), where the dataset fills
    /// the view slots by feature key: every slot not named `masked` is open. Recorded
    /// frames only read whether a slot is open, so open slots carry `View::Top` as a
    /// stand-in camera.
    pub fn frame_spec_for_dataset(&self) -> FrameSpec {
        FrameSpec {
            image_size: self.image_size,
            views: self.views.iter().map(|v| (v != "masked").then_some(View::Top)).collect(),
            history_stride: self.history_stride,
            chunk: self.chunk_size,
            state_dim: self.state_dim,
            action_dim: self.action_dim,
        }
    }

    /// The layout for `demos`: recorded episodes fill slots by dataset feature
    /// ([`Self::frame_spec_for_dataset`]), the built-in suite renders named cameras.
    pub fn frame_spec_for(&self, demos: &[robofl_data::Demonstration]) -> Result<FrameSpec, ConfigError> {
        let recorded = demos.iter().any(|d| matches!(d.frames, robofl_data::EpisodeFrames::Recorded(_)));
        if recorded {
            Ok(self.frame_spec_for_dataset())
        } else {
            self.frame_spec()
        }
    }

    pub fn frame_spec(&self) -> Result<FrameSpec, ConfigError> {
        let views = self
            .views
            .iter()
            .map(|v| match v.as_str() {
                "top" => Ok(Some(View::Top)),
                "wrist" => Ok(Some(View::Wrist)),
                "masked" => Ok(None),
                other => Err(ConfigError::Invalid {
                    file: self.name.clone(),
                    field: "views",
                    message: format!(
                        "view '{other}' is not rendered by the built-in suite (top, wrist, masked)"
                    ),
                }),
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(FrameSpec {
            image_size: self.image_size,
            views,
            history_stride: self.history_stride,
            chunk: self.chunk_size,
            state_dim: self.state_dim,
            action_dim: self.action_dim,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_validate() {
        let tiny = ModelConfig::preset("tiny").unwrap();
        assert_eq!(tiny.num_layers, 2);
        let big = ModelConfig::preset("internvla-a1-3b").unwrap();
        assert_eq!((big.num_layers, big.und.hidden, big.und.mlp), (28, 2048, 6144));
        assert_eq!((big.gen.hidden, big.act.hidden, big.act.mlp), (1024, 1024, 3072));
        assert_eq!((big.num_heads, big.head_dim, big.num_kv_heads), (16, 128, 8));
        assert_eq!((big.state_dim, big.action_dim, big.chunk_size, big.num_views()), (32, 32, 50, 3));
    }

    #[test]
    fn invalid_config_names_the_field() {
        let text = TINY.replace("num_kv_heads = 2", "num_kv_heads = 3");
        let err = ModelConfig::parse(&text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("bad.toml") && err.contains("num_kv_heads"), "{err}");
        let err = ModelConfig::parse("name = 1", "x.toml").unwrap_err().to_string();
        assert!(err.starts_with("x.toml"), "{err}");
    }

    /// Hand count for InternVLA-A1-3B with r = 16 on q/k/v/o/gate/up/down of all three
    /// paths and on the state projection, plus the shared action head:
    /// U per layer 16·(4096 + 2·3072 + 4096 + 3·8192) = 622,592;
    /// G and A per layer 16·(3072 + 2·2048 + 3072 + 3·4096) = 360,448 each;
    /// 28 layers → 37,617,664; state projection 16·(32 + 1024) = 16,896;
    /// head (32·1024 + 1024) + (1024·32 + 32) + (2048·1024 + 1024) + (1024² + 1024) = 3,214,368.
    #[test]
    fn internvla_lora_client_params_match_hand_count() {
        let big = ModelConfig::preset("internvla-a1-3b").unwrap();
        let lora = LoraConfig::default();
        assert_eq!(big.action_head_params(), 3_214_368);
        assert_eq!(big.lora_client_params(&lora), 37_617_664 + 16_896 + 3_214_368);
        assert_eq!(big.adapted_modules().len(), 28 * 21 + 1);
    }
}
