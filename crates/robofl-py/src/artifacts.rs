//! What a federation reads and writes, from Python: bases, adapters, the wire objects,
//! the offline PCEA conversion of a server MoE checkpoint, and the communication
//! accounting of the paper's Table 3.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use robofl_adapters::{LoraConfig, TensorMap};
use robofl_federation::comm;
use robofl_federation::conversion::{convert_checkpoint, CheckpointWeights};
use robofl_federation::messages::{mib, num_params};
use robofl_federation::method::Method;
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_model::checkpoint::{save_adapter_tensors, ADAPTER_FILE, BASE_FILE};
use robofl_model::ModelConfig;
use robofl_net::wire::{decode_download, decode_upload};
use serde::Serialize;

use crate::robofl_error;

/// `value` as the Python object its JSON reads as.
pub(crate) fn to_python<'py>(py: Python<'py>, value: &impl Serialize) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(value).map_err(robofl_error)?;
    py.import("json")?.call_method1("loads", (text,))
}

/// `{name: shape}` of a tensor map.
fn shapes<'py>(py: Python<'py>, tensors: &TensorMap) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    for (name, t) in tensors {
        out.set_item(name, t.shape.clone())?;
    }
    Ok(out)
}

/// A base checkpoint (`base.safetensors`, or the directory holding it): its model config
/// and parameter count. The weights are checked against the config as `robofl` loads them.
#[pyfunction]
pub fn read_base<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let file = if path.is_dir() { path.join(BASE_FILE) } else { path };
    let model =
        robofl_model::checkpoint::load_base(&file, &robofl_model::default_device()).map_err(robofl_error)?;
    let out = PyDict::new(py);
    out.set_item("file", file)?;
    out.set_item("model", model.config.name.clone())?;
    out.set_item("params", model.config.base_params())?;
    out.set_item("config", to_python(py, &model.config)?)?;
    Ok(out)
}

/// An adapter checkpoint (`adapter.safetensors`, a deployment's `client_K.safetensors`, or
/// a directory holding `adapter.safetensors`): its adapter kind, the model it was trained
/// for, and `{tensor: shape}`. With `base`, it must have been trained for that base.
#[pyfunction]
#[pyo3(signature = (path, base = None))]
pub fn read_adapter<'py>(
    py: Python<'py>,
    path: PathBuf,
    base: Option<PathBuf>,
) -> PyResult<Bound<'py, PyDict>> {
    let file = if path.is_dir() { path.join(ADAPTER_FILE) } else { path };
    let (tensors, kind, config) = robofl_model::checkpoint::read_adapter(&file).map_err(robofl_error)?;
    if let Some(base) = base {
        let base_file = if base.is_dir() { base.join(BASE_FILE) } else { base };
        let base_model = robofl_model::checkpoint::load_base(&base_file, &robofl_model::default_device())
            .map_err(robofl_error)?;
        if base_model.config != config {
            return Err(robofl_error(format!(
                "{}: adapter was trained for model '{}', not the base {}",
                file.display(),
                config.name,
                base_file.display()
            )));
        }
    }
    let out = PyDict::new(py);
    out.set_item("file", file)?;
    out.set_item("model", config.name.clone())?;
    out.set_item("kind", to_python(py, &kind)?)?;
    out.set_item("params", num_params(&tensors))?;
    out.set_item("tensors", shapes(py, &tensors)?)?;
    Ok(out)
}

/// What a download object holds: round, client, adapter kind, parameters and logical MiB
/// (fp32), the wire bytes, and `{tensor: shape}` under `adapter` and `head`.
#[pyfunction]
pub fn describe_download<'py>(py: Python<'py>, download: &[u8]) -> PyResult<Bound<'py, PyDict>> {
    let d = decode_download(download, "download").map_err(robofl_error)?;
    let out = PyDict::new(py);
    out.set_item("round", d.round)?;
    out.set_item("client", d.client)?;
    out.set_item("adapter_kind", to_python(py, &d.adapter_kind)?)?;
    out.set_item("expert_ids", d.expert_ids.clone())?;
    out.set_item("params", d.params())?;
    out.set_item("mib", mib(d.params()))?;
    out.set_item("wire_bytes", download.len())?;
    out.set_item("adapter", shapes(py, &d.adapter)?)?;
    out.set_item("head", shapes(py, &d.head)?)?;
    Ok(out)
}

/// What an upload object holds: round, client, the silo's frames, the client's metrics,
/// routed experts' usage, parameters and logical MiB (fp32), the wire bytes.
#[pyfunction]
pub fn describe_upload<'py>(py: Python<'py>, upload: &[u8]) -> PyResult<Bound<'py, PyDict>> {
    let u = decode_upload(upload, "upload").map_err(robofl_error)?;
    let out = PyDict::new(py);
    out.set_item("round", u.round)?;
    out.set_item("client", u.client)?;
    out.set_item("frames", u.frames)?;
    out.set_item("metrics", to_python(py, &u.metrics)?)?;
    out.set_item("expert_usage", u.expert_usage.clone())?;
    out.set_item("params", u.params())?;
    out.set_item("mib", mib(u.params()))?;
    out.set_item("wire_bytes", upload.len())?;
    Ok(out)
}

/// `robofl convert`: a server MoE checkpoint (`server_moe.safetensors`) into the global
/// adapter (`out/global/adapter.safetensors`) and each client's personalized adapter
/// (`out/client_K/adapter.safetensors`), with PCEA's weights from the checkpoint's evidence
/// (`weights="pcea"`) or 1/E (`"uniform"`), at `rank` (default: the experts'). Returns the
/// files written, the global one first.
#[pyfunction]
#[pyo3(signature = (moe, out, rank = None, weights = "pcea"))]
pub fn convert_moe(moe: PathBuf, out: PathBuf, rank: Option<usize>, weights: &str) -> PyResult<Vec<PathBuf>> {
    let choice = match weights {
        "pcea" => CheckpointWeights::Pcea,
        "uniform" => CheckpointWeights::Uniform,
        other => return Err(robofl_error(format!("weights: '{other}' is neither 'pcea' nor 'uniform'"))),
    };
    let ckpt = MoeCheckpoint::load(&moe).map_err(robofl_error)?;
    let converted = convert_checkpoint(&ckpt, rank, choice)
        .map_err(|e| robofl_error(format!("{}: {e}", moe.display())))?;
    let mut files = Vec::new();
    let mut write = |dir: PathBuf, adapter: &TensorMap| -> PyResult<()> {
        let file = dir.join(ADAPTER_FILE);
        let all = robofl_adapters::tensor_store::merged(adapter, &converted.head);
        save_adapter_tensors(&file, &all, &converted.kind, &ckpt.model_config).map_err(robofl_error)?;
        files.push(file);
        Ok(())
    };
    write(out.join("global"), &converted.global)?;
    for (k, personal) in converted.personalized.iter().enumerate() {
        write(out.join(format!("client_{k}")), personal)?;
    }
    Ok(files)
}

/// The paper's accounting per client and round (Table 3) for `model` (a preset name or a
/// model TOML): trainable client parameters, parameters up and down, logical MiB per round
/// (fp32, up plus down), and client and server parameter memory. `experts` is E of the
/// server bank (K for MoSAIC), `client_experts` E_c of a FedMoE client (default E / 2).
#[pyfunction]
#[pyo3(signature = (model, method, experts, rank = None, alpha = None, client_experts = None))]
pub fn resources<'py>(
    py: Python<'py>,
    model: &str,
    method: &str,
    experts: usize,
    rank: Option<usize>,
    alpha: Option<f32>,
    client_experts: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let config = ModelConfig::load(model).map_err(robofl_error)?;
    let method: Method = method.parse().map_err(robofl_error)?;
    let mut lora: LoraConfig = toml::from_str("").map_err(robofl_error)?;
    lora.rank = rank.unwrap_or(lora.rank);
    lora.alpha = alpha.unwrap_or(lora.alpha);
    lora.check(config.narrowest_adapted_width()).map_err(|e| robofl_error(format!("lora.{e}")))?;
    let most = robofl_run::limits::MAX_EXPERTS;
    if experts == 0 || experts > most {
        return Err(robofl_error(format!("experts: {experts} is not between 1 and {most}")));
    }
    let client_experts = client_experts.unwrap_or((experts / 2).max(1));
    if client_experts == 0 || client_experts > experts {
        return Err(robofl_error(format!("client_experts: {client_experts} is not between 1 and {experts}")));
    }
    to_python(py, &comm::resources(&config, method, &lora, experts, client_experts))
}
