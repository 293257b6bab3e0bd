//! Model layer of robofl: the three-path world-action model (paper, Method
//! "Preliminary").
//!
//! - [`activation`]: softmax and SiLU whose backward reuses the forward's values;
//! - [`config`]: model presets and shapes, the list of adapted modules;
//! - [`mot`]: the three-path Mixture-of-Transformers layer and block-causal mask;
//! - [`flow_matching`]: interpolation, target, loss, time distribution, Euler sampler;
//! - [`model`]: the [`WorldActionModel`] (embeddings, heads, prefix-cached sampling);
//! - [`batch`]: host frames → tensors, and the frozen image tokenizer of path G;
//! - [`optim`]: AdamW, global-norm clipping, warmup + cosine schedule;
//! - [`checkpoint`]: safetensors checkpoints keyed by module path;
//! - [`data_parallel`]: one training step's batch in shards on all cores, gradients summed;
//! - [`trainer`]: the training loop shared by pretraining, centralized LoRA and clients;
//! - [`policy`]: closed-loop evaluation on the built-in suite;
//! - [`routing`]: pooled router distributions q^P per module triplet, load balancing.

pub mod activation;
pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod data_parallel;
pub mod flow_matching;
pub mod internvla;
pub mod model;
pub mod mot;
pub mod norm;
pub mod optim;
pub mod policy;
pub mod routing;
pub mod trainer;

pub use config::ModelConfig;

/// The compute device: CPU (`flex`) by default, the first CUDA GPU when built with the
/// `cuda` feature.
pub fn default_device() -> burn::tensor::Device {
    #[cfg(feature = "cuda")]
    {
        burn::tensor::Device::cuda(0)
    }
    #[cfg(not(feature = "cuda"))]
    {
        burn::tensor::Device::flex()
    }
}
pub use model::{TrainScope, WorldActionModel};
