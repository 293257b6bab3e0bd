//! One LoRA adapter: `ΔW = γ B A`, `γ = α / r` (paper, "Routed Expert Integration" with
//! E = 1; settings table: r = 16, α = 32, dropout 0.05).

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::{context::ForwardContext, init};

/// LoRA hyper-parameters (paper, "MoSAIC Configuration").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    /// r, the adapter rank.
    #[serde(default = "default_rank")]
    pub rank: usize,
    /// α; the effective scale is γ = α / r.
    #[serde(default = "default_alpha")]
    pub alpha: f32,
    /// Dropout on the adapter's input.
    #[serde(default = "default_dropout")]
    pub dropout: f32,
}

fn default_rank() -> usize {
    16
}
fn default_alpha() -> f32 {
    32.0
}
fn default_dropout() -> f32 {
    0.05
}

impl Default for LoraConfig {
    fn default() -> Self {
        LoraConfig { rank: default_rank(), alpha: default_alpha(), dropout: default_dropout() }
    }
}

/// A LoRA setting that would fail or do nothing; each names its field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoraConfigError {
    #[error("rank: {rank} must be at least 1 and at most {narrowest} (the narrowest adapted module)")]
    Rank { rank: usize, narrowest: usize },
    #[error("alpha: {0} must be finite and greater than 0")]
    Alpha(f32),
    #[error("dropout: {0} must be in [0, 1)")]
    Dropout(f32),
}

impl LoraConfig {
    /// `1 ≤ r ≤ narrowest` (a rank past a module's width adds parameters and nothing
    /// else), α finite and positive, dropout in `[0, 1)`.
    pub fn check(&self, narrowest: usize) -> Result<(), LoraConfigError> {
        if self.rank == 0 || self.rank > narrowest {
            return Err(LoraConfigError::Rank { rank: self.rank, narrowest });
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(LoraConfigError::Alpha(self.alpha));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(LoraConfigError::Dropout(self.dropout));
        }
        Ok(())
    }

    /// γ = α / r.
    pub fn scale(&self) -> f32 {
        self.alpha / self.rank as f32
    }

    /// Trainable parameters of one adapter on a `d_in → d_out` projection.
    pub fn num_params(&self, d_in: usize, d_out: usize) -> usize {
        self.rank * (d_in + d_out)
    }
}

#[derive(Module, Debug)]
pub struct Lora {
    /// A, `(r, d_in)`: Kaiming-uniform as PEFT.
    pub lora_a: Param<Tensor<2>>,
    /// B, `(d_out, r)`: zero, so a fresh adapter leaves the base unchanged.
    pub lora_b: Param<Tensor<2>>,
    #[module(skip)]
    pub scale: f32,
    #[module(skip)]
    pub dropout: f32,
}

impl Lora {
    pub fn new(config: &LoraConfig, d_in: usize, d_out: usize, seed: u64, device: &Device) -> Self {
        let r = config.rank;
        let a = init::uniform(r * d_in, init::kaiming_uniform_bound(d_in), seed);
        Lora {
            lora_a: Param::from_tensor(init::tensor(a, [r, d_in], device)),
            lora_b: Param::from_tensor(Tensor::zeros([d_out, r], device)),
            scale: config.scale(),
            dropout: config.dropout,
        }
    }

    pub fn rank(&self) -> usize {
        self.lora_a.val().dims()[0]
    }

    /// `γ B A dropout(x)` for rows `x: (N, d_in)`.
    pub fn delta(&self, x: Tensor<2>, ctx: &mut ForwardContext) -> Tensor<2> {
        let x = ctx.dropout(x, self.dropout);
        x.matmul(self.lora_a.val().transpose()).matmul(self.lora_b.val().transpose()).mul_scalar(self.scale)
    }

    /// The dense residual `ΔW = γ B A`, `(d_out, d_in)`.
    pub fn delta_weight(&self) -> Tensor<2> {
        self.lora_b.val().matmul(self.lora_a.val()).mul_scalar(self.scale)
    }
}
