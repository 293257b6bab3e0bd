//! Module-path-keyed tensors: collect them from a burn module, apply them to one, and
//! store them as safetensors (f32, little-endian) with string metadata.
//!
//! Files are written to a temporary sibling and renamed, so a crash never leaves a
//! half-written checkpoint under the final name.

use robofl_data::atomic_file::write_atomically;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// A tensor on the host: row-major f32 values and their shape.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        HostTensor { shape, data }
    }

    pub fn from_tensor<const D: usize>(t: &Tensor<D>) -> Self {
        let data = t.to_data().convert::<f32>();
        HostTensor { shape: t.dims().to_vec(), data: data.try_to_vec::<f32>().expect("f32 tensor data") }
    }

    pub fn to_tensor<const D: usize>(&self, device: &burn::tensor::Device) -> Tensor<D> {
        Tensor::from_data(TensorData::new(self.data.clone(), self.shape.clone()), device)
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }
}

pub type TensorMap = BTreeMap<String, HostTensor>;

#[derive(Debug, thiserror::Error)]
pub enum TensorStoreError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: not a readable safetensors file: {reason}")]
    Format { file: PathBuf, reason: String },
    #[error("{file}: tensor '{key}' has dtype {dtype}, expected F32")]
    Dtype { file: PathBuf, key: String, dtype: String },
    #[error("tensor '{key}' has shape {found:?}, the model expects {expected:?}")]
    Shape { key: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("tensor '{key}' is not a parameter of this model")]
    Unknown { key: String },
    #[error("tensor '{key}' is missing")]
    Missing { key: String },
    #[error("tensor '{key}' holds a non-finite value")]
    NonFinite { key: String },
    #[error("tensor '{key}': {reason}")]
    Encode { key: String, reason: String },
}

/// Tracks the dotted module path while burn walks a module tree.
#[derive(Default)]
struct PathTracker(Vec<String>);

impl PathTracker {
    fn enter(&mut self, name: &str) {
        self.0.push(name.to_string());
    }
    fn exit(&mut self) {
        self.0.pop();
    }
    fn key(&self) -> String {
        self.0.join(".")
    }
}

struct Collector<'a, F: Fn(&str) -> bool> {
    path: PathTracker,
    keep: &'a F,
    out: TensorMap,
}

impl<F: Fn(&str) -> bool> ModuleVisitor for Collector<'_, F> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let key = self.path.key();
        if (self.keep)(&key) {
            self.out.insert(key, HostTensor::from_tensor(&param.val()));
        }
    }
}

/// The union of two maps with disjoint keys (an adapter and the action head, say); on a
/// shared key `b` wins.
pub fn merged(a: &TensorMap, b: &TensorMap) -> TensorMap {
    let mut out = a.clone();
    out.extend(b.iter().map(|(k, v)| (k.clone(), v.clone())));
    out
}

/// The entries of `tensors` whose key satisfies `keep`.
pub fn filtered(tensors: &TensorMap, keep: impl Fn(&str) -> bool) -> TensorMap {
    tensors.iter().filter(|(k, _)| keep(k)).map(|(k, v)| (k.clone(), v.clone())).collect()
}

/// Every float parameter of `module` whose path satisfies `keep`.
pub fn collect<M: Module>(module: &M, keep: impl Fn(&str) -> bool) -> TensorMap {
    let mut c = Collector { path: PathTracker::default(), keep: &keep, out: TensorMap::new() };
    module.visit(&mut c);
    c.out
}

/// Every float parameter path of `module`, with its shape.
pub fn parameter_shapes<M: Module>(module: &M) -> BTreeMap<String, Vec<usize>> {
    struct Shapes(PathTracker, BTreeMap<String, Vec<usize>>);
    impl ModuleVisitor for Shapes {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.0.enter(name);
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.0.exit();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.1.insert(self.0.key(), param.lazy_shape().to_vec());
        }
    }
    let mut s = Shapes(PathTracker::default(), BTreeMap::new());
    module.visit(&mut s);
    s.1
}

struct Applier<'a> {
    path: PathTracker,
    tensors: &'a TensorMap,
    used: Vec<String>,
    error: Option<TensorStoreError>,
}

impl ModuleMapper for Applier<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let key = self.path.key();
        let Some(host) = self.tensors.get(&key) else { return param };
        self.used.push(key.clone());
        // Shape and device are read without initializing a lazy placeholder.
        let expected = param.lazy_shape().to_vec();
        if host.shape != expected {
            self.error.get_or_insert(TensorStoreError::Shape { key, expected, found: host.shape.clone() });
            return param;
        }
        if host.data.iter().any(|v| !v.is_finite()) {
            self.error.get_or_insert(TensorStoreError::NonFinite { key });
            return param;
        }
        let fresh: Tensor<D> = host.to_tensor(&param.lazy_device());
        let id = param.id;
        param.transform_for_load(fresh, id)
    }
}

/// Overwrite the parameters of `module` named in `tensors` (parameter ids and
/// trainability are kept). Every key must name a parameter of the right shape; every
/// parameter whose path satisfies `required` must be present. On error the module is
/// returned unchanged inside nothing: callers keep their own copy to fall back on.
pub fn apply<M: Module>(
    module: M,
    tensors: &TensorMap,
    required: impl Fn(&str) -> bool,
) -> Result<M, TensorStoreError> {
    let shapes = parameter_shapes(&module);
    for key in tensors.keys() {
        if !shapes.contains_key(key) {
            return Err(TensorStoreError::Unknown { key: key.clone() });
        }
    }
    for key in shapes.keys() {
        if required(key) && !tensors.contains_key(key) {
            return Err(TensorStoreError::Missing { key: key.clone() });
        }
    }
    let mut a = Applier { path: PathTracker::default(), tensors, used: Vec::new(), error: None };
    let module = module.map(&mut a);
    match a.error {
        Some(e) => Err(e),
        None => Ok(module),
    }
}

/// Write `tensors` and `metadata` to `file` (temporary file, then rename).
pub fn save(
    file: &Path,
    tensors: &TensorMap,
    metadata: &BTreeMap<String, String>,
) -> Result<(), TensorStoreError> {
    let io = |source| TensorStoreError::Io { file: file.to_path_buf(), source };
    let serialized = to_bytes(tensors, metadata)?;
    write_atomically(file, &serialized).map_err(io)
}

/// `tensors` and `metadata` as safetensors bytes (what [`save`] writes, what crosses the
/// network). The same tensors and metadata always give the same bytes.
pub fn to_bytes(
    tensors: &TensorMap,
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, TensorStoreError> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.data.iter().flat_map(|v| v.to_le_bytes()).collect(), t.shape.clone()))
        .collect();
    let mut views: Vec<(String, TensorView<'_>)> = Vec::with_capacity(bytes.len());
    for (k, b, s) in &bytes {
        let view = TensorView::new(Dtype::F32, s.clone(), b)
            .map_err(|e| TensorStoreError::Encode { key: k.clone(), reason: e.to_string() })?;
        views.push((k.clone(), view));
    }
    let meta: std::collections::HashMap<String, String> = metadata.clone().into_iter().collect();
    let encoded = safetensors::serialize(views, Some(meta))
        .map_err(|e| TensorStoreError::Encode { key: "(all)".into(), reason: e.to_string() })?;
    Ok(canonical_header(encoded))
}

/// The header of a safetensors file, as its format defines it.
#[derive(serde::Serialize, serde::Deserialize)]
struct Header {
    #[serde(rename = "__metadata__", default, skip_serializing_if = "BTreeMap::is_empty")]
    metadata: BTreeMap<String, String>,
    #[serde(flatten)]
    tensors: BTreeMap<String, HeaderTensor>,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct HeaderTensor {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: [usize; 2],
}

/// `safetensors::serialize` writes the metadata from a `HashMap`, in a different order in
/// every process; the header is rewritten here with sorted keys (same offsets, same
/// 8-byte padding), so that a run repeated with the same config and seed writes the same
/// bytes.
fn canonical_header(encoded: Vec<u8>) -> Vec<u8> {
    let n = u64::from_le_bytes(encoded[..8].try_into().expect("8 bytes")) as usize;
    let header: Header =
        serde_json::from_slice(&encoded[8..8 + n]).expect("safetensors wrote a valid header");
    let mut text = serde_json::to_vec(&header).expect("a header serializes");
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + encoded.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&encoded[8 + n..]);
    out
}

/// Read every tensor (all must be F32) and the metadata of a safetensors file.
pub fn load(file: &Path) -> Result<(TensorMap, BTreeMap<String, String>), TensorStoreError> {
    let bytes =
        std::fs::read(file).map_err(|source| TensorStoreError::Io { file: file.to_path_buf(), source })?;
    from_bytes(&bytes, file)
}

/// Parse safetensors bytes; `origin` names where they came from in errors (a file, a peer).
pub fn from_bytes(
    bytes: &[u8],
    origin: &Path,
) -> Result<(TensorMap, BTreeMap<String, String>), TensorStoreError> {
    let file = origin;
    let format = |reason: String| TensorStoreError::Format { file: file.to_path_buf(), reason };
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| format(e.to_string()))?;
    let metadata: BTreeMap<String, String> =
        header.metadata().clone().unwrap_or_default().into_iter().collect();
    let st = SafeTensors::deserialize(bytes).map_err(|e| format(e.to_string()))?;
    let mut out = TensorMap::new();
    for (key, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(TensorStoreError::Dtype {
                file: file.to_path_buf(),
                key,
                dtype: format!("{:?}", view.dtype()),
            });
        }
        let data =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.insert(key, HostTensor::new(view.shape().to_vec(), data));
    }
    Ok((out, metadata))
}
