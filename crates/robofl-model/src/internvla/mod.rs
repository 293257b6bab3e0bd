//! The real InternVLA-A1-3B architecture (upstream `QwenA1`, built on Qwen3-VL), as
//! opposed to the stand-in [`crate::model::WorldActionModel`]:
//!
//! - [`config`]: the `[backbone]` sizes upstream hard-codes (vision tower, M-RoPE, tokens);
//! - [`vision`]: Qwen3-VL's vision tower and patch merger;
//! - [`cosmos`]: the frozen Cosmos image tokenizer's encoder (images → generation latents);
//! - [`processor`], [`image`]: upstream's image preprocessing (resize with pad, the
//!   Qwen3-VL processor's smart resize, antialiased bicubic, normalisation, patch order);
//! - [`rope`]: 2-D vision rotary, interleaved M-RoPE and Qwen3-VL's position rule;
//! - [`masks`]: upstream's block attention masks;
//! - [`inputs`]: the model's inputs and the checks that refuse what does not fit;
//! - [`model`]: embeddings of the three paths, the training forward with both losses, and
//!   prefix-cached sampling; the joint layers are [`crate::mot::MotLayer`] with QK-norm;
//! - [`checkpoint`]: upstream checkpoint directories; [`names`]: the one parameter-name
//!   mapping; [`storage`]: f32 or bf16 storage of the loaded base;
//! - [`parity`]: the named intermediates `robofl parity` writes;
//! - [`peft`]: PEFT LoRA adapters both ways, in upstream module names;
//! - [`prompt`]: the prefix prompt (image blocks per view, the task text through Qwen's
//!   tokenizer.json);
//! - [`observation`]: raw camera frames, task text and state into one [`Observation`].

pub mod checkpoint;
pub mod config;
pub mod cosmos;
pub mod image;
pub mod inputs;
pub mod masks;
pub mod model;
pub mod names;
pub mod observation;
pub mod parity;
pub mod peft;
pub mod processor;
pub mod prompt;
pub mod rope;
pub mod storage;
pub mod vision;

pub use config::{BackboneConfig, VisionConfig};
pub use model::{InputError, InternVlaA1, Observation, Sampled, TrainingPass};
