//! Model layer of robofl: the three-path world-action model (paper, Method
//! "Preliminary").
//!
//! - [`config`]: model presets and shapes, the list of adapted modules;
//! - [`mot`]: the three-path Mixture-of-Transformers layer and block-causal mask;
//! - [`flow_matching`]: interpolation, target, loss, time distribution, Euler sampler;
//! - [`model`]: the [`WorldActionModel`] (embeddings, heads, prefix-cached sampling);
//! - [`batch`]: host frames → tensors, and the frozen image tokenizer of path G;
//! - [`optim`]: AdamW, global-norm clipping, warmup + cosine schedule;
//! - [`checkpoint`]: safetensors checkpoints keyed by module path;
//! - [`trainer`]: the training loop shared by pretraining, centralized LoRA and clients;
//! - [`policy`]: closed-loop evaluation on the built-in suite.

pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod flow_matching;
pub mod model;
pub mod mot;
pub mod norm;
pub mod optim;
pub mod policy;
pub mod trainer;

pub use config::ModelConfig;
pub use model::{TrainScope, WorldActionModel};
