//! A checkpoint as a policy: observation map in, action chunk out, under the
//! checkpoint's [`PolicyIo`] (keys, image size, normalization, delta actions).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::Device;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use robofl_adapters::ForwardContext;
use robofl_data::io::PolicyIo;
use robofl_data::{FrameSpec, Observation};
use robofl_model::batch::Batcher;
use robofl_model::checkpoint::{self, ADAPTER_FILE, BASE_FILE};
use robofl_model::flow_matching::sample_noise;
use robofl_model::WorldActionModel;

use crate::msgpack_numpy::{map, NdArray};

pub use robofl_data::io::POLICY_IO_FILE;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    #[error(transparent)]
    PolicyIo(#[from] robofl_data::io::PolicyIoError),
    #[error("model config: {0}")]
    Config(#[from] robofl_model::config::ConfigError),
    #[error("{file}: {message}")]
    Contract { file: PathBuf, message: String },
}

/// Why one request could not be answered (sent back to the client).
#[derive(Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct RequestError(pub String);

pub struct ServedPolicy {
    pub model: WorldActionModel,
    pub io: PolicyIo,
    spec: FrameSpec,
    batcher: Batcher,
    device: Device,
    /// Where the weights came from, for the metadata frame.
    pub checkpoint: String,
}

/// The images a connection saw on its previous request (the generation path's past frame
/// when the client sends none).
pub type ViewHistory = Vec<Option<Vec<u8>>>;

/// A contract read from a file must fit the model it is served with: one image key per
/// view slot, the model's image size, widths no wider than the model's (a mismatch would
/// otherwise reach the batcher's shape checks while the serving lock is held).
fn check_contract(io: &PolicyIo, model: &robofl_model::ModelConfig) -> Result<(), String> {
    if io.image_keys.len() != model.num_views() {
        return Err(format!(
            "{} image keys for the model's {} view slots",
            io.image_keys.len(),
            model.num_views()
        ));
    }
    if io.image_size != model.image_size {
        return Err(format!("image_size {} for a model of {}", io.image_size, model.image_size));
    }
    if io.state_dim > model.state_dim || io.action_dim > model.action_dim {
        return Err(format!(
            "state width {} / action width {} exceed the model's {} / {}",
            io.state_dim, io.action_dim, model.state_dim, model.action_dim
        ));
    }
    Ok(())
}

impl ServedPolicy {
    /// The base in `base_dir`, with the adapter at `adapter` (a file, or a directory
    /// holding `adapter.safetensors`) if given. The I/O contract is the adapter's
    /// `policy_io.json`, else the base's, else the built-in suite's.
    pub fn load(base_dir: &Path, adapter: Option<&Path>, device: &Device) -> Result<Self, PolicyError> {
        let mut model = checkpoint::load_base(&base_dir.join(BASE_FILE), device)?;
        let mut io = None;
        let mut source = base_dir.display().to_string();
        if let Some(a) = adapter {
            let file = if a.is_dir() { a.join(ADAPTER_FILE) } else { a.to_path_buf() };
            model = checkpoint::load_adapter(&file, model)?.0;
            let dir = file.parent().unwrap_or(Path::new(".")).to_path_buf();
            io = PolicyIo::load(&dir)?.map(|io| (io, dir));
            source = file.display().to_string();
        }
        if io.is_none() {
            io = PolicyIo::load(base_dir)?.map(|io| (io, base_dir.to_path_buf()));
        }
        let io = match io {
            Some((io, dir)) => {
                check_contract(&io, &model.config)
                    .map_err(|message| PolicyError::Contract { file: dir.join(POLICY_IO_FILE), message })?;
                io
            }
            None => {
                let suite = model.config.frame_spec()?;
                PolicyIo::builtin(suite.image_size, &suite.views)
            }
        };
        // Only the widths and the image size are read from the layout when serving.
        let spec = model.config.frame_spec_for_dataset();
        let batcher = Batcher::new(&model.config, io.action_dim);
        Ok(ServedPolicy { model, io, spec, batcher, device: device.clone(), checkpoint: source })
    }

    /// Key of the optional past image of a view (`history_stride` steps earlier).
    pub fn past_key(image_key: &str) -> String {
        format!("{image_key}_past")
    }

    /// The metadata frame: everything a client needs to build observations.
    pub fn metadata(&self) -> Value {
        let io = &self.io;
        let keys = |past: bool| {
            Value::Array(
                io.image_keys
                    .iter()
                    .flatten()
                    .map(|k| Value::String(if past { Self::past_key(k) } else { k.clone() }.into()))
                    .collect(),
            )
        };
        let size = io.image_size as u64;
        map(vec![
            ("server", Value::String("robofl".into())),
            ("checkpoint", Value::String(self.checkpoint.clone().into())),
            ("model", Value::String(self.model.config.name.clone().into())),
            ("image_keys", keys(false)),
            ("past_image_keys", keys(true)),
            ("image_shape", Value::Array(vec![Value::from(size), Value::from(size), Value::from(3u64)])),
            ("state_key", Value::String(io.state_key.clone().into())),
            ("state_dim", Value::from(io.state_dim as u64)),
            ("prompt_key", Value::String(io.prompt_key.clone().into())),
            ("action_dim", Value::from(io.action_dim as u64)),
            ("action_horizon", Value::from(self.model.config.chunk_size as u64)),
            ("history_stride", Value::from(self.model.config.history_stride as u64)),
            ("normalization", Value::String(format!("{:?}", io.normalization).into())),
            ("action_mode", Value::String(format!("{:?}", io.action_mode).into())),
            ("data_source", Value::String(io.source.clone().into())),
        ])
    }

    /// One observation in, one action chunk (`H × action_dim`, robot units) out.
    pub fn infer(
        &self,
        request: &Value,
        history: &mut ViewHistory,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Vec<usize>, Vec<f32>), RequestError> {
        let bad = |m: String| RequestError(m);
        let Value::Map(entries) = request else {
            return Err(bad("the observation must be a map of keys to values".into()));
        };
        let fields: BTreeMap<String, &Value> =
            entries.iter().filter_map(|(k, v)| k.as_str().map(|k| (k.to_string(), v))).collect();
        let io = &self.io;
        let get =
            |k: &str| fields.get(k).copied().ok_or_else(|| bad(format!("observation key '{k}' is missing")));
        let array = |k: &str| -> Result<NdArray, RequestError> {
            NdArray::from_value(get(k)?)
                .ok_or_else(|| bad(format!("'{k}' must be a numpy array")))?
                .map_err(|e| bad(format!("'{k}': {e}")))
        };
        let prompt = match get(&io.prompt_key)? {
            Value::String(s) => s.as_str().unwrap_or_default().to_string(),
            _ => return Err(bad(format!("'{}' must be a string", io.prompt_key))),
        };
        let state = array(&io.state_key)?.to_f32().map_err(|e| bad(format!("'{}': {e}", io.state_key)))?;
        if state.len() != io.state_dim {
            return Err(bad(format!(
                "'{}' has {} values, the policy expects {}",
                io.state_key,
                state.len(),
                io.state_dim
            )));
        }
        if state.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("'{}' holds a non-finite value", io.state_key)));
        }
        let mut views = Vec::with_capacity(io.image_keys.len());
        let mut past = Vec::with_capacity(io.image_keys.len());
        for (slot, key) in io.image_keys.iter().enumerate() {
            let Some(key) = key else {
                views.push(None);
                past.push(None);
                continue;
            };
            let now = self.image(&array(key)?, key)?;
            let before = match fields.get(&Self::past_key(key)) {
                Some(_) => self.image(&array(&Self::past_key(key))?, &Self::past_key(key))?,
                None => history.get(slot).cloned().flatten().unwrap_or_else(|| now.clone()),
            };
            views.push(Some(now));
            past.push(Some(before));
        }
        let observation = Observation {
            instruction: prompt,
            views: views.clone(),
            past_views: past,
            state: self.spec.pad(&io.normalize_state(&state)),
        };
        *history = views;
        let (h, a) = (self.model.config.chunk_size, self.model.config.action_dim);
        let batch = self.batcher.observations(&[&observation], &self.device);
        let noise = sample_noise([1, h, a], rng, &self.device);
        let chunk = self.model.sample_actions(&batch, noise, &mut ForwardContext::eval());
        let chunk: Vec<f32> = chunk.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 actions");
        let real = io.action_dim.min(a);
        let mut out = Vec::with_capacity(h * real);
        for step in 0..h {
            out.extend(io.action_to_robot(&chunk[step * a..step * a + real], &state));
        }
        Ok((vec![h, real], out))
    }

    /// A `size × size × 3` uint8 image (HWC, or CHW as LeRobot stores video frames).
    fn image(&self, a: &NdArray, key: &str) -> Result<Vec<u8>, RequestError> {
        let s = self.io.image_size;
        if a.dtype != "|u1" {
            return Err(RequestError(format!("'{key}' has dtype {}, images must be uint8", a.dtype)));
        }
        if a.shape == [s, s, 3] {
            return Ok(a.data.clone());
        }
        if a.shape == [3, s, s] {
            let mut out = vec![0u8; s * s * 3];
            for c in 0..3 {
                for p in 0..s * s {
                    out[p * 3 + c] = a.data[c * s * s + p];
                }
            }
            return Ok(out);
        }
        Err(RequestError(format!(
            "'{key}' has shape {:?}, the policy expects [{s}, {s}, 3] (resize with openpi_client.image_tools.resize_with_pad)",
            a.shape
        )))
    }
}
