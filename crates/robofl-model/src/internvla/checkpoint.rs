//! Upstream checkpoint directories.
//!
//! A directory holds `model.safetensors`, or shards listed by
//! `model.safetensors.index.json` (`weight_map`: name → shard file). Tensors may be F32,
//! BF16 or F16; they are widened to f32, or, with [`BaseStorage::Bf16`], the projection
//! matrices and the token table that the checkpoint stores in bf16 stay bf16. Names map
//! to ours through [`super::names`]. Of the Cosmos tokenizer, the encoder's tensors
//! (`model.cosmos._enc_model.…`) are loaded when the config has `[backbone.cosmos]` and
//! read past otherwise; the decoder's are always read past.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use robofl_adapters::tensor_store::{self, HostTensor, TensorMap};
use robofl_adapters::{ModulePath, Part, PathKind, Projection};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::names::TIED_EMBEDDING;
pub use super::names::{destination, upstream_name, Destination};
use super::storage::keep_in_bf16;
pub use super::storage::BaseStorage;
use super::InternVlaA1;
use crate::config::ModelConfig;

pub const SINGLE_FILE: &str = "model.safetensors";
pub const INDEX_FILE: &str = "model.safetensors.index.json";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{dir}: neither {SINGLE_FILE} nor {INDEX_FILE} is there")]
    NotACheckpoint { dir: PathBuf },
    #[error("{file}: {reason}")]
    Format { file: PathBuf, reason: String },
    #[error("{file}: tensor '{key}' has dtype {dtype}; F32, BF16 and F16 are read")]
    Dtype { file: PathBuf, key: String, dtype: String },
    #[error("{file}: tensor '{key}' holds a non-finite value")]
    NonFinite { file: PathBuf, key: String },
    #[error("{dir}: the checkpoint does not fit the model: {}", describe_mismatch(.missing, .unexpected, .misshaped))]
    Mismatch {
        dir: PathBuf,
        /// Upstream names the model needs and the checkpoint lacks.
        missing: Vec<String>,
        /// Checkpoint names that are no parameter of the model.
        unexpected: Vec<String>,
        /// `(upstream name, checkpoint shape, shape the model expects)`.
        misshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    },
}

pub(crate) fn describe_mismatch(
    missing: &[String],
    unexpected: &[String],
    misshaped: &[(String, Vec<usize>, Vec<usize>)],
) -> String {
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("{} missing ({})", missing.len(), missing.join(", ")));
    }
    if !unexpected.is_empty() {
        parts.push(format!("{} unexpected ({})", unexpected.len(), unexpected.join(", ")));
    }
    if !misshaped.is_empty() {
        let list: Vec<String> = misshaped
            .iter()
            .map(|(k, found, want)| format!("{k}: {found:?}, the model expects {want:?}"))
            .collect();
        parts.push(format!("{} mis-shaped ({})", misshaped.len(), list.join("; ")));
    }
    parts.join("; ")
}

/// The shard files of a checkpoint directory.
pub fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let index = dir.join(INDEX_FILE);
    if index.is_file() {
        let text = std::fs::read_to_string(&index)
            .map_err(|source| CheckpointError::Io { file: index.clone(), source })?;
        #[derive(serde::Deserialize)]
        struct Index {
            weight_map: BTreeMap<String, String>,
        }
        let parsed: Index = serde_json::from_str(&text).map_err(|e| CheckpointError::Format {
            file: index.clone(),
            reason: format!("not a safetensors index: {e}"),
        })?;
        let files: BTreeSet<&String> = parsed.weight_map.values().collect();
        let mut out = Vec::new();
        for f in files {
            let p = Path::new(f);
            if p.is_absolute() || p.components().any(|c| !matches!(c, std::path::Component::Normal(_))) {
                return Err(CheckpointError::Format {
                    file: index.clone(),
                    reason: format!("shard '{f}' is not a file name inside the checkpoint directory"),
                });
            }
            out.push(dir.join(p));
        }
        return Ok(out);
    }
    let single = dir.join(SINGLE_FILE);
    if single.is_file() {
        return Ok(vec![single]);
    }
    Err(CheckpointError::NotACheckpoint { dir: dir.to_path_buf() })
}

/// The Haar filter buffer of upstream's Cosmos encoder (a TorchScript module keeps it in
/// its state); its first value is the tap the encoder computes with.
pub const COSMOS_WAVELETS: &str = "model.cosmos._enc_model.encoder.patcher.wavelets";

/// Every tensor of one shard that robofl reads (parameters, and the Cosmos Haar buffer),
/// widened to f32, under upstream names; others (the tokenizer's integer buffers, its
/// decoder) are not decoded.
pub fn read_shard(file: &Path) -> Result<TensorMap, CheckpointError> {
    read_widened(file, |key| matches!(destination(key), Destination::Parameter(_)) || key == COSMOS_WAVELETS)
}

/// Every tensor of a safetensors file whose name `keep` accepts, F32, BF16 or F16 widened
/// to f32 and checked finite (PyTorch saves adapters and checkpoints in the model's dtype).
pub fn read_widened(file: &Path, keep: impl Fn(&str) -> bool) -> Result<TensorMap, CheckpointError> {
    let bytes = read_file(file)?;
    let st = deserialize(file, &bytes)?;
    let mut out = TensorMap::new();
    for (key, view) in st.tensors() {
        if keep(&key) {
            let tensor = widen(file, &key, &view)?;
            out.insert(key, tensor);
        }
    }
    Ok(out)
}

fn read_file(file: &Path) -> Result<Vec<u8>, CheckpointError> {
    std::fs::read(file).map_err(|source| CheckpointError::Io { file: file.to_path_buf(), source })
}

fn deserialize<'a>(file: &Path, bytes: &'a [u8]) -> Result<SafeTensors<'a>, CheckpointError> {
    SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Format {
        file: file.to_path_buf(),
        reason: format!("not a safetensors file: {e}"),
    })
}

/// One tensor widened to f32 and checked finite.
fn widen(file: &Path, key: &str, view: &TensorView<'_>) -> Result<HostTensor, CheckpointError> {
    let data = view.data();
    let values: Vec<f32> = match view.dtype() {
        Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Dtype::BF16 => {
            data.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
        }
        Dtype::F16 => data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        other => {
            return Err(CheckpointError::Dtype {
                file: file.to_path_buf(),
                key: key.to_string(),
                dtype: format!("{other:?}"),
            })
        }
    };
    if values.iter().any(|v| !v.is_finite()) {
        return Err(CheckpointError::NonFinite { file: file.to_path_buf(), key: key.to_string() });
    }
    Ok(HostTensor::new(view.shape().to_vec(), values))
}

/// The model's base parameters (adapters are not in upstream checkpoints).
pub fn base_parameter_shapes(model: &InternVlaA1) -> BTreeMap<String, Vec<usize>> {
    let adapter_suffixes: Vec<&str> =
        Part::ALL.iter().filter(|p| p.is_adapter()).map(|p| p.suffix()).collect();
    tensor_store::parameter_shapes(model)
        .into_iter()
        .filter(|(k, _)| !adapter_suffixes.iter().any(|s| k.ends_with(s)))
        .collect()
}

/// The base parameters of an InternVLA-A1 of `config`, from the sizes alone (so a 3B
/// checkpoint is checked before 13 GB are allocated). A test keeps this equal to
/// [`base_parameter_shapes`] of a built model.
pub fn expected_shapes(config: &ModelConfig) -> BTreeMap<String, Vec<usize>> {
    let mut out = BTreeMap::new();
    let Some(backbone) = &config.backbone else { return out };
    let v = &backbone.vision;
    let mut put = |k: String, shape: Vec<usize>| {
        out.insert(k, shape);
    };
    let linear = |put: &mut dyn FnMut(String, Vec<usize>), name: &str, d_in: usize, d_out: usize| {
        put(format!("{name}.weight"), vec![d_out, d_in]);
        put(format!("{name}.bias"), vec![d_out]);
    };
    let norm = |put: &mut dyn FnMut(String, Vec<usize>), name: &str, width: usize| {
        put(format!("{name}.weight"), vec![width]);
        put(format!("{name}.bias"), vec![width]);
    };
    let (d, merged) = (v.hidden, v.hidden * v.spatial_merge_size.pow(2));
    linear(&mut put, "vision.patch_embed", v.patch_values(), d);
    put("vision.pos_embed".into(), vec![v.num_position_embeddings, d]);
    for i in 0..v.depth {
        let b = format!("vision.blocks.{i}");
        norm(&mut put, &format!("{b}.norm1"), d);
        norm(&mut put, &format!("{b}.norm2"), d);
        linear(&mut put, &format!("{b}.qkv"), d, 3 * d);
        linear(&mut put, &format!("{b}.proj"), d, d);
        linear(&mut put, &format!("{b}.fc1"), d, v.mlp);
        linear(&mut put, &format!("{b}.fc2"), v.mlp, d);
    }
    let mergers = std::iter::once(("vision.merger".to_string(), d))
        .chain((0..v.deepstack_layers.len()).map(|k| (format!("vision.deepstack_mergers.{k}"), merged)));
    for (m, width) in mergers {
        norm(&mut put, &format!("{m}.norm"), width);
        linear(&mut put, &format!("{m}.fc1"), merged, merged);
        linear(&mut put, &format!("{m}.fc2"), merged, config.und.hidden);
    }
    put("embed_tokens".into(), vec![config.vocab_size, config.und.hidden]);
    for l in 0..config.num_layers {
        for path in PathKind::ALL {
            let hidden = config.path_dims(path).hidden;
            let p = format!("layers.{l}.{}", path.segment());
            put(format!("{p}.input_norm.weight"), vec![hidden]);
            put(format!("{p}.post_attention_norm.weight"), vec![hidden]);
            put(format!("{p}.self_attn.q_norm.weight"), vec![config.head_dim]);
            put(format!("{p}.self_attn.k_norm.weight"), vec![config.head_dim]);
            for projection in Projection::ALL {
                let (d_in, d_out) = config.projection_shape(path, projection);
                put(ModulePath::layer(l, path, projection).key(Part::BaseWeight), vec![d_out, d_in]);
            }
        }
    }
    let (dg, da, c, s) = (config.gen.hidden, config.act.hidden, config.latent_dim, backbone.scale_factor);
    put("und_norm.weight".into(), vec![config.und.hidden]);
    put("gen_norm.weight".into(), vec![dg]);
    put("act_norm.weight".into(), vec![da]);
    linear(&mut put, "cosmos_in_proj", c, dg);
    linear(&mut put, "downsample_conv", dg * s * s, dg);
    put("upsample_conv.weight".into(), vec![dg, dg, s, s]);
    put("upsample_conv.bias".into(), vec![dg]);
    norm(&mut put, "cosmos_out_layer_norm", dg);
    linear(&mut put, "cosmos_out_proj", dg, c);
    put(ModulePath::StateProj.key(Part::BaseWeight), vec![da, config.state_dim]);
    put(ModulePath::StateProj.key(Part::BaseBias), vec![da]);
    linear(&mut put, "action_in_proj", config.action_dim, da);
    linear(&mut put, "action_time_mlp_in", 2 * da, da);
    linear(&mut put, "action_time_mlp_out", da, da);
    linear(&mut put, "action_out_proj", da, config.action_dim);
    if let Some(cosmos) = &backbone.cosmos {
        // The encoder is small (tens of MB at full size): its shapes come from building it.
        let encoder = super::cosmos::CosmosEncoder::new(cosmos, &crate::default_device());
        for (k, shape) in tensor_store::parameter_shapes(&encoder) {
            out.insert(format!("cosmos.{k}"), shape);
        }
    }
    out
}

/// Checks an upstream checkpoint directory against `config` from the file headers
/// alone: every base parameter present once with its shape (a flattened convolution
/// counts as its kernel's shape). One error lists all missing, unexpected and
/// mis-shaped names.
pub fn check(config: &ModelConfig, dir: &Path) -> Result<(), CheckpointError> {
    check_files(&expected_shapes(config), dir, &shard_files(dir)?)
}

/// [`load_stored`] with every tensor widened to f32.
pub fn load(model: InternVlaA1, dir: &Path) -> Result<InternVlaA1, CheckpointError> {
    load_stored(model, dir, BaseStorage::F32)
}

/// [`check`], then loads the directory into `model`, shard by shard (peak memory: the
/// model, one shard's bytes and [`LOAD_BATCH_BYTES`] of widened tensors), holding the base
/// as `storage` says.
pub fn load_stored(
    model: InternVlaA1,
    dir: &Path,
    storage: BaseStorage,
) -> Result<InternVlaA1, CheckpointError> {
    load_in_batches(model, dir, storage, LOAD_BATCH_BYTES)
}

/// [`load_stored`], writing widened tensors into the model whenever `batch_bytes` of them
/// are held (tests pass 1: one tensor at a time).
#[doc(hidden)]
pub fn load_in_batches(
    model: InternVlaA1,
    dir: &Path,
    storage: BaseStorage,
    batch_bytes: usize,
) -> Result<InternVlaA1, CheckpointError> {
    let files = shard_files(dir)?;
    let expected = base_parameter_shapes(&model);
    check_files(&expected, dir, &files)?;
    let mut model = model;
    for file in &files {
        let bytes = read_file(file)?;
        let shard = deserialize(file, &bytes)?;
        let mut names = shard.names();
        names.sort();
        let mut batch = Batch::default();
        for name in names {
            let view = shard.tensor(name).map_err(|e| CheckpointError::Format {
                file: file.clone(),
                reason: format!("tensor '{name}': {e}"),
            })?;
            if name == COSMOS_WAVELETS {
                if let Some(cosmos) = model.cosmos.as_mut() {
                    cosmos.wavelet = haar_tap(file, &widen(file, name, &view)?)?;
                }
                continue;
            }
            let Destination::Parameter(key) = destination(name) else { continue };
            let Some(shape) = expected.get(&key) else { continue };
            let mut tensor = widen(file, name, &view)?;
            tensor.shape = shape.clone();
            if storage == BaseStorage::Bf16 && view.dtype() == Dtype::BF16 {
                batch.narrow.insert(key.clone());
            }
            batch.bytes += tensor.numel() * 4;
            batch.tensors.insert(key, tensor);
            if batch.bytes >= batch_bytes {
                model = std::mem::take(&mut batch).apply(model, file)?;
            }
        }
        model = batch.apply(model, file)?;
    }
    Ok(model)
}

/// f32 bytes widened before they are written into the model: what loading holds beside
/// the model and the shard's own bytes.
const LOAD_BATCH_BYTES: usize = 256 << 20;

#[derive(Default)]
struct Batch {
    tensors: TensorMap,
    /// Keys of `tensors` to keep in bf16 once written.
    narrow: BTreeSet<String>,
    bytes: usize,
}

impl Batch {
    fn apply(self, model: InternVlaA1, file: &Path) -> Result<InternVlaA1, CheckpointError> {
        if self.tensors.is_empty() {
            return Ok(model);
        }
        let model = tensor_store::apply(model, &self.tensors, |_| false)
            .map_err(|e| CheckpointError::Format { file: file.to_path_buf(), reason: e.to_string() })?;
        drop(self.tensors);
        Ok(if self.narrow.is_empty() { model } else { keep_in_bf16(model, &self.narrow) })
    }
}

/// The Haar filter tap the Cosmos encoder computes with: the first value of its buffer.
fn haar_tap(file: &Path, wavelets: &HostTensor) -> Result<f32, CheckpointError> {
    let tap = wavelets.data.first().copied().unwrap_or(f32::NAN);
    if !(tap > 0.0 && tap <= 1.0) {
        return Err(CheckpointError::Format {
            file: file.to_path_buf(),
            reason: format!("'{COSMOS_WAVELETS}' starts with {tap}, not a Haar tap in (0, 1]"),
        });
    }
    Ok(tap)
}

fn check_files(
    expected: &BTreeMap<String, Vec<usize>>,
    dir: &Path,
    files: &[PathBuf],
) -> Result<(), CheckpointError> {
    // Names and shapes only (headers), so a wrong checkpoint costs no tensor reads.
    let mut seen: BTreeMap<String, String> = BTreeMap::new();
    let mut unexpected = Vec::new();
    let mut misshaped = Vec::new();
    for file in files {
        for (name, shape) in header_shapes(file)? {
            match destination(&name) {
                Destination::Ignored => {}
                Destination::Unknown => unexpected.push(name),
                Destination::Parameter(ours) => {
                    let Some(want) = expected.get(&ours) else {
                        // A model built without the Cosmos encoder reads its tensors past.
                        let has_cosmos = expected.keys().any(|k| k.starts_with("cosmos."));
                        if !ours.starts_with("cosmos.") || has_cosmos {
                            unexpected.push(name);
                        }
                        continue;
                    };
                    if shape.iter().product::<usize>() != want.iter().product::<usize>()
                        || !compatible(&shape, want)
                    {
                        misshaped.push((name.clone(), shape, want.clone()));
                    }
                    if let Some(previous) = seen.insert(ours, name.clone()) {
                        if TIED_EMBEDDING.contains(&previous.as_str())
                            && TIED_EMBEDDING.contains(&name.as_str())
                        {
                            continue;
                        }
                        unexpected.push(name);
                    }
                }
            }
        }
    }
    let missing: Vec<String> = expected
        .keys()
        .filter(|k| !seen.contains_key(*k))
        .map(|k| upstream_name(k).unwrap_or_else(|| k.clone()))
        .collect();
    if !(missing.is_empty() && unexpected.is_empty() && misshaped.is_empty()) {
        return Err(CheckpointError::Mismatch { dir: dir.to_path_buf(), missing, unexpected, misshaped });
    }
    Ok(())
}

/// A checkpoint shape fits ours when equal, or when it is a convolution kernel whose
/// flattening is our linear map (same leading dimension, or the 4-D transposed kernel).
fn compatible(found: &[usize], want: &[usize]) -> bool {
    found == want || (found.len() > want.len() && found.first() == want.first())
}

fn header_shapes(file: &Path) -> Result<Vec<(String, Vec<usize>)>, CheckpointError> {
    use std::io::Read;
    let format = |reason: String| CheckpointError::Format { file: file.to_path_buf(), reason };
    let io = |source| CheckpointError::Io { file: file.to_path_buf(), source };
    let mut f = std::fs::File::open(file).map_err(io)?;
    let total = f.metadata().map_err(io)?.len();
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|e| format(format!("not a safetensors file: {e}")))?;
    let n = u64::from_le_bytes(len);
    if n > total.saturating_sub(8) || n > 100 << 20 {
        return Err(format(format!("not a safetensors file: header of {n} bytes in a {total}-byte file")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(io)?;
    let value: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| format(format!("not a safetensors header: {e}")))?;
    let Some(entries) = value.as_object() else { return Err(format("not a safetensors header".into())) };
    let mut out = Vec::new();
    for (name, entry) in entries {
        if name == "__metadata__" {
            continue;
        }
        let shape = entry
            .get("shape")
            .and_then(|s| s.as_array())
            .and_then(|dims| dims.iter().map(|d| d.as_u64().map(|d| d as usize)).collect::<Option<Vec<_>>>())
            .ok_or_else(|| format(format!("tensor '{name}' has no shape")))?;
        out.push((name.clone(), shape));
    }
    Ok(out)
}
