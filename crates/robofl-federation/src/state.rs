//! Persistent state of a federation participant between rounds — what a resumed run
//! needs to continue bit-identically: adapter and head parameters, optimizer moments,
//! the frame loader's position, a strategy's aggregates. One [`StateBlob`] is one
//! safetensors file: tensors under dotted prefixes, everything else as JSON metadata.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use robofl_adapters::{tensor_store, TensorMap, TensorStoreError};
use serde::de::DeserializeOwned;
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error(transparent)]
    Store(#[from] TensorStoreError),
    #[error("{file}: {message}")]
    Invalid { file: PathBuf, message: String },
}

/// Tensors and metadata of one participant's state.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StateBlob {
    pub tensors: TensorMap,
    pub meta: BTreeMap<String, String>,
    /// The file it was read from, for error messages.
    pub source: PathBuf,
}

impl StateBlob {
    pub fn new() -> Self {
        Self::default()
    }

    fn invalid(&self, message: String) -> StateError {
        StateError::Invalid { file: self.source.clone(), message }
    }

    /// Store `map` under `prefix.` (keys keep their module paths after the prefix).
    pub fn put_tensors(&mut self, prefix: &str, map: &TensorMap) {
        for (k, t) in map {
            self.tensors.insert(format!("{prefix}.{k}"), t.clone());
        }
    }

    /// Every tensor stored under `prefix.`, with the prefix removed (possibly none).
    pub fn tensors_under(&self, prefix: &str) -> TensorMap {
        let p = format!("{prefix}.");
        self.tensors
            .range(p.clone()..)
            .take_while(|(k, _)| k.starts_with(&p))
            .map(|(k, t)| (k[p.len()..].to_string(), t.clone()))
            .collect()
    }

    /// The tensors under `prefix.`, which must not be empty.
    pub fn required_tensors(&self, prefix: &str) -> Result<TensorMap, StateError> {
        let map = self.tensors_under(prefix);
        if map.is_empty() {
            return Err(self.invalid(format!("no tensors under '{prefix}.'")));
        }
        Ok(map)
    }

    pub fn put_meta(&mut self, key: &str, value: impl Into<String>) {
        self.meta.insert(key.to_string(), value.into());
    }

    pub fn put_json(&mut self, key: &str, value: &impl Serialize) {
        self.put_meta(key, serde_json::to_string(value).expect("state metadata serializes"));
    }

    /// Metadata entries under `prefix.`, with the prefix removed.
    pub fn meta_under(&self, prefix: &str) -> BTreeMap<String, String> {
        let p = format!("{prefix}.");
        self.meta.iter().filter_map(|(k, v)| k.strip_prefix(&p).map(|s| (s.to_string(), v.clone()))).collect()
    }

    pub fn json<T: DeserializeOwned>(&self, key: &str) -> Result<T, StateError> {
        let text = self.meta.get(key).ok_or_else(|| self.invalid(format!("metadata '{key}' is missing")))?;
        serde_json::from_str(text).map_err(|e| self.invalid(format!("metadata '{key}': {e}")))
    }

    /// An error about this blob's entry `what`.
    pub fn error(&self, what: &str, message: impl std::fmt::Display) -> StateError {
        self.invalid(format!("{what}: {message}"))
    }

    /// Written to a temporary sibling, then renamed.
    pub fn save(&self, file: &Path) -> Result<(), StateError> {
        tensor_store::save(file, &self.tensors, &self.meta)?;
        Ok(())
    }

    pub fn load(file: &Path) -> Result<Self, StateError> {
        let (tensors, meta) = tensor_store::load(file)?;
        Ok(StateBlob { tensors, meta, source: file.to_path_buf() })
    }
}
