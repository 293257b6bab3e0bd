//! Checkpoints: safetensors files whose tensor keys are module paths.
//!
//! A checkpoint directory holds:
//!
//! | file | tensors | metadata |
//! |---|---|---|
//! | `base.safetensors` | every base weight (everything but adapters) | `format = robofl-base-v1`, `model_config` (TOML) |
//! | `adapter.safetensors` | adapter factors (`….lora.lora_a`, `….lora.lora_b`, or `….experts.*`) and the shared action head (`action_*`) | `format = robofl-adapter-v1`, `adapter` (JSON), `model_config` |
//! | `optimizer.safetensors` | AdamW moments `{param}.exp_avg`, `{param}.exp_avg_sq` | `format = robofl-adamw-v1`, `step`, `param_steps`, `config` |
//!
//! LoRA factors use PEFT's orientation: `lora_a` is `(r, d_in)`, `lora_b` is `(d_out, r)`,
//! and base weights are `(d_out, d_in)` as PyTorch stores them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::Device;
use robofl_adapters::{tensor_store, AdapterKind, TensorStoreError};

use crate::config::{ConfigError, ModelConfig};
use crate::model::{is_action_head_path, is_adapter_path, WorldActionModel};

pub const BASE_FILE: &str = "base.safetensors";
pub const ADAPTER_FILE: &str = "adapter.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(transparent)]
    Store(#[from] TensorStoreError),
    #[error("{file}: {message}")]
    Invalid { file: PathBuf, message: String },
    #[error("{file}: model config: {source}")]
    Config { file: PathBuf, source: ConfigError },
}

fn invalid(file: &Path, message: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid { file: file.to_path_buf(), message: message.into() }
}

fn config_metadata(model: &WorldActionModel) -> String {
    toml::to_string(&model.config).expect("model config serializes")
}

fn read_config(file: &Path, meta: &BTreeMap<String, String>) -> Result<ModelConfig, CheckpointError> {
    let text = meta.get("model_config").ok_or_else(|| invalid(file, "metadata 'model_config' is missing"))?;
    ModelConfig::parse(text, &file.display().to_string())
        .map_err(|source| CheckpointError::Config { file: file.to_path_buf(), source })
}

fn check_format(file: &Path, meta: &BTreeMap<String, String>, expected: &str) -> Result<(), CheckpointError> {
    match meta.get("format") {
        Some(f) if f == expected => Ok(()),
        Some(f) => Err(invalid(file, format!("metadata 'format' is '{f}', expected '{expected}'"))),
        None => Err(invalid(file, format!("metadata 'format' is missing (expected '{expected}')"))),
    }
}

/// Write every base weight of `model` to `file`.
pub fn save_base(file: &Path, model: &WorldActionModel) -> Result<(), CheckpointError> {
    let tensors = tensor_store::collect(model, |p| !is_adapter_path(p));
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "robofl-base-v1".to_string());
    meta.insert("model_config".to_string(), config_metadata(model));
    tensor_store::save(file, &tensors, &meta)?;
    Ok(())
}

/// A model with the base weights of `file` and no adapters.
pub fn load_base(file: &Path, device: &Device) -> Result<WorldActionModel, CheckpointError> {
    let (tensors, meta) = tensor_store::load(file)?;
    check_format(file, &meta, "robofl-base-v1")?;
    let config = read_config(file, &meta)?;
    let model = WorldActionModel::new(&config, &AdapterKind::None, 0, device);
    let model = tensor_store::apply(model, &tensors, |_| true).map_err(|e| invalid(file, e.to_string()))?;
    Ok(model)
}

/// Write the adapters of `model` (described by `kind`) and its shared action head.
pub fn save_adapter(
    file: &Path,
    model: &WorldActionModel,
    kind: &AdapterKind,
) -> Result<(), CheckpointError> {
    let tensors = tensor_store::collect(model, |p| is_adapter_path(p) || is_action_head_path(p));
    save_adapter_tensors(file, &tensors, kind, &model.config)
}

/// Write adapter (and head) tensors produced elsewhere — a federation's downloads, an
/// offline conversion — in the same layout as [`save_adapter`].
pub fn save_adapter_tensors(
    file: &Path,
    tensors: &tensor_store::TensorMap,
    kind: &AdapterKind,
    config: &ModelConfig,
) -> Result<(), CheckpointError> {
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "robofl-adapter-v1".to_string());
    meta.insert("adapter".to_string(), serde_json::to_string(kind).expect("adapter kind serializes"));
    meta.insert("model_config".to_string(), toml::to_string(config).expect("model config serializes"));
    tensor_store::save(file, tensors, &meta)?;
    Ok(())
}

/// An adapter file's tensors, its adapter kind and the model config it was trained for.
pub fn read_adapter(
    file: &Path,
) -> Result<(tensor_store::TensorMap, AdapterKind, ModelConfig), CheckpointError> {
    let (tensors, meta) = tensor_store::load(file)?;
    check_format(file, &meta, "robofl-adapter-v1")?;
    let config = read_config(file, &meta)?;
    let kind: AdapterKind = meta
        .get("adapter")
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| invalid(file, "metadata 'adapter' is missing or unreadable"))?;
    config.check_adapter_kind(&kind).map_err(|e| invalid(file, format!("metadata 'adapter': {e}")))?;
    Ok((tensors, kind, config))
}

/// Attach the adapter stored in `file` to `model` (replacing its action head too).
pub fn load_adapter(
    file: &Path,
    model: WorldActionModel,
) -> Result<(WorldActionModel, AdapterKind), CheckpointError> {
    let (tensors, kind, config) = read_adapter(file)?;
    if config != model.config {
        return Err(invalid(file, format!("adapter was trained for model '{}', not this base", config.name)));
    }
    let model = model.with_adapters(&kind, 0);
    let model = tensor_store::apply(model, &tensors, |p| is_adapter_path(p) || is_action_head_path(p))
        .map_err(|e| invalid(file, e.to_string()))?;
    Ok((model, kind))
}
