//! The server MoE checkpoint, saved every round before conversion (paper, appendix
//! "Parameter exchange"). One safetensors file, `server_moe.safetensors`:
//!
//! | tensors | `{module}.experts.lora_a` `(E, r, d_in)`, `{module}.experts.lora_b` `(E, d_out, r)`, `{module}.experts.router.weight` `(E, d_in)` (and `{module}.experts.router.context` `(E, d_u)` for routers that read task evidence), the shared action head `action_*` |
//! |---|---|
//! | metadata | `format = robofl-moe-v1`, `method`, `round`, `adapter` (JSON [`AdapterKind`]), `model_config` (TOML), `evidence` (JSON PCEA evidence, or `null`) |
//!
//! Slot e of every bank is client e's expert. `robofl convert` turns this file into the
//! global adapter and the per-client adapters offline.

use std::collections::BTreeMap;
use std::path::Path;

use robofl_adapters::pcea::Evidence;
use robofl_adapters::{tensor_store, AdapterKind, TensorMap, TensorStoreError};
use robofl_model::model::{is_action_head_path, is_adapter_path};
use robofl_model::ModelConfig;

pub const MOE_FILE: &str = "server_moe.safetensors";
const FORMAT: &str = "robofl-moe-v1";

#[derive(Clone, Debug)]
pub struct MoeCheckpoint {
    pub method: String,
    pub round: usize,
    pub adapter_kind: AdapterKind,
    pub model_config: ModelConfig,
    /// Experts, routers and the action head.
    pub tensors: TensorMap,
    pub evidence: Option<Evidence>,
}

#[derive(Debug, thiserror::Error)]
pub enum MoeCheckpointError {
    #[error(transparent)]
    Store(#[from] TensorStoreError),
    #[error("{file}: metadata '{field}': {message}")]
    Metadata { file: String, field: &'static str, message: String },
}

impl MoeCheckpoint {
    /// The expert banks and routers, and the action head, apart.
    pub fn split(&self) -> (TensorMap, TensorMap) {
        (
            tensor_store::filtered(&self.tensors, is_adapter_path),
            tensor_store::filtered(&self.tensors, is_action_head_path),
        )
    }

    pub fn save(&self, file: &Path) -> Result<(), MoeCheckpointError> {
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert("method".to_string(), self.method.clone());
        meta.insert("round".to_string(), self.round.to_string());
        meta.insert("adapter".to_string(), serde_json::to_string(&self.adapter_kind).expect("serializable"));
        meta.insert("model_config".to_string(), toml::to_string(&self.model_config).expect("serializable"));
        meta.insert("evidence".to_string(), serde_json::to_string(&self.evidence).expect("serializable"));
        tensor_store::save(file, &self.tensors, &meta)?;
        Ok(())
    }

    pub fn load(file: &Path) -> Result<Self, MoeCheckpointError> {
        let (tensors, meta) = tensor_store::load(file)?;
        let name = file.display().to_string();
        let field = |field: &'static str| {
            meta.get(field).ok_or_else(|| MoeCheckpointError::Metadata {
                file: name.clone(),
                field,
                message: "missing".into(),
            })
        };
        let bad = |field: &'static str, message: String| MoeCheckpointError::Metadata {
            file: name.clone(),
            field,
            message,
        };
        if field("format")? != FORMAT {
            return Err(bad("format", format!("is '{}', expected '{FORMAT}'", field("format")?)));
        }
        let adapter_kind: AdapterKind =
            serde_json::from_str(field("adapter")?).map_err(|e| bad("adapter", e.to_string()))?;
        if !matches!(adapter_kind, AdapterKind::Experts { .. }) {
            return Err(bad("adapter", "is not an expert bank".into()));
        }
        let model_config = ModelConfig::parse(field("model_config")?, &name)
            .map_err(|e| bad("model_config", e.to_string()))?;
        model_config.check_adapter_kind(&adapter_kind).map_err(|e| bad("adapter", e.to_string()))?;
        Ok(MoeCheckpoint {
            method: field("method")?.clone(),
            round: field("round")?.parse().map_err(|_| bad("round", "is not a number".into()))?,
            adapter_kind,
            model_config,
            tensors,
            evidence: serde_json::from_str(field("evidence")?).map_err(|e| bad("evidence", e.to_string()))?,
        })
    }
}
