//! A checkpoint as a policy: observation map in, action chunk out, under the
//! checkpoint's [`PolicyIo`] (keys, image size, normalization, delta actions). Two
//! models: the stand-in ([`WorldActionModel`], a robofl base checkpoint) and the real
//! InternVLA-A1 ([`InternVlaA1`], an upstream checkpoint directory).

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
use robofl_model::internvla::observation::observe;
use robofl_model::internvla::prompt::PromptTokenizer;
use robofl_model::internvla::{checkpoint as upstream, peft, InternVlaA1};
use robofl_model::{ModelConfig, WorldActionModel};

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
    #[error(transparent)]
    Upstream(#[from] upstream::CheckpointError),
    #[error(transparent)]
    Peft(#[from] peft::PeftError),
    #[error(transparent)]
    Prompt(#[from] robofl_model::internvla::prompt::PromptError),
    #[error("{0}")]
    Model(String),
}

/// Why one request could not be answered (sent back to the client).
#[derive(Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct RequestError(pub String);

enum Backend {
    StandIn { model: Box<WorldActionModel>, spec: Box<FrameSpec>, batcher: Box<Batcher> },
    InternVla { model: Box<InternVlaA1>, tokenizer: Box<PromptTokenizer> },
}

pub struct ServedPolicy {
    backend: Backend,
    pub io: PolicyIo,
    device: Device,
    /// Where the weights came from, for the metadata frame.
    pub checkpoint: String,
}

/// One camera image as received: `height × width × 3` bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewImage {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

/// The images a connection saw on its previous request (the generation path's past frame
/// when the client sends none).
pub type ViewHistory = Vec<Option<ViewImage>>;

/// A contract read from a file must fit the model it is served with: one image key per
/// view slot, widths no wider than the model's (a mismatch would otherwise reach the
/// model's shape checks while the serving lock is held). The stand-in also needs the
/// model's image size; InternVLA-A1 resizes any image but reuses the first view for
/// missing ones, so that slot needs a key.
fn check_contract(io: &PolicyIo, model: &ModelConfig, internvla: bool) -> Result<(), String> {
    if io.image_keys.len() != model.num_views() {
        return Err(format!(
            "{} image keys for the model's {} view slots",
            io.image_keys.len(),
            model.num_views()
        ));
    }
    if !internvla && io.image_size != model.image_size {
        return Err(format!("image_size {} for a model of {}", io.image_size, model.image_size));
    }
    if internvla && io.image_keys.first().is_none_or(Option::is_none) {
        return Err(
            "the first view slot must have an image key (upstream reuses it for missing views)".into()
        );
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
                check_contract(&io, &model.config, false)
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
        let backend =
            Backend::StandIn { model: Box::new(model), spec: Box::new(spec), batcher: Box::new(batcher) };
        Ok(ServedPolicy { backend, io, device: device.clone(), checkpoint: source })
    }

    /// An upstream InternVLA-A1 checkpoint directory, sized by `config` (with
    /// `[backbone]`), its prompts through `tokenizer` (Qwen's `tokenizer.json`), with a PEFT
    /// adapter if given. The I/O contract is the directory's `policy_io.json`, else raw
    /// state and actions of the model's widths under `observation/images/<view>`,
    /// `observation/state` and `prompt`. `storage` says how the frozen base is held.
    pub fn load_internvla(
        dir: &Path,
        config: &ModelConfig,
        tokenizer: &Path,
        adapter: Option<&Path>,
        storage: upstream::BaseStorage,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let backbone = config.backbone.as_ref().ok_or_else(|| {
            PolicyError::Model(format!("model '{}' has no [backbone] section: not InternVLA-A1", config.name))
        })?;
        upstream::check(config, dir)?;
        let tokenizer = PromptTokenizer::from_file(tokenizer, config.max_instruction_tokens)?;
        let model = InternVlaA1::new(config, &robofl_adapters::AdapterKind::None, 0, device)
            .map_err(|e| PolicyError::Model(e.to_string()))?;
        let mut model = upstream::load_stored(model, dir, storage)?;
        let mut source = dir.display().to_string();
        if let Some(a) = adapter {
            let adapter = peft::read(a, config)?;
            model = peft::attach(model, &adapter, 0)
                .map_err(|e| PolicyError::Model(format!("{}: {e}", a.display())))?;
            source = format!("{source} + {}", a.display());
        }
        let io = match PolicyIo::load(dir)? {
            Some(io) => {
                check_contract(&io, config, true)
                    .map_err(|message| PolicyError::Contract { file: dir.join(POLICY_IO_FILE), message })?;
                io
            }
            None => PolicyIo {
                source: source.clone(),
                image_keys: config.views.iter().map(|v| Some(format!("observation/images/{v}"))).collect(),
                image_size: backbone.processor.image_size,
                state_key: "observation/state".into(),
                state_dim: config.state_dim,
                action_dim: config.action_dim,
                prompt_key: "prompt".into(),
                ..PolicyIo::builtin(backbone.processor.image_size, &[])
            },
        };
        let backend = Backend::InternVla { model: Box::new(model), tokenizer: Box::new(tokenizer) };
        Ok(ServedPolicy { backend, io, device: device.clone(), checkpoint: source })
    }

    /// The served model's config.
    pub fn model_config(&self) -> &ModelConfig {
        match &self.backend {
            Backend::StandIn { model, .. } => &model.config,
            Backend::InternVla { model, .. } => &model.config,
        }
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
            ("model", Value::String(self.model_config().name.clone().into())),
            ("image_keys", keys(false)),
            ("past_image_keys", keys(true)),
            ("image_shape", Value::Array(vec![Value::from(size), Value::from(size), Value::from(3u64)])),
            ("state_key", Value::String(io.state_key.clone().into())),
            ("state_dim", Value::from(io.state_dim as u64)),
            ("prompt_key", Value::String(io.prompt_key.clone().into())),
            ("action_dim", Value::from(io.action_dim as u64)),
            ("action_horizon", Value::from(self.model_config().chunk_size as u64)),
            ("history_stride", Value::from(self.model_config().history_stride as u64)),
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
        let any_size = matches!(self.backend, Backend::InternVla { .. });
        let mut views = Vec::with_capacity(io.image_keys.len());
        let mut past = Vec::with_capacity(io.image_keys.len());
        for (slot, key) in io.image_keys.iter().enumerate() {
            let Some(key) = key else {
                views.push(None);
                past.push(None);
                continue;
            };
            let now = self.image(&array(key)?, key, any_size)?;
            let before = match fields.get(&Self::past_key(key)) {
                Some(_) => self.image(&array(&Self::past_key(key))?, &Self::past_key(key), any_size)?,
                None => history.get(slot).cloned().flatten().unwrap_or_else(|| now.clone()),
            };
            views.push(Some(now));
            past.push(Some(before));
        }
        *history = views.clone();
        let normalized = io.normalize_state(&state);
        let (chunk, h, a) = match &self.backend {
            Backend::StandIn { model, spec, batcher } => {
                let bytes =
                    |v: &[Option<ViewImage>]| v.iter().map(|i| i.as_ref().map(|i| i.data.clone())).collect();
                let observation = Observation {
                    instruction: prompt,
                    views: bytes(&views),
                    past_views: bytes(&past),
                    state: spec.pad(&normalized),
                };
                let (h, a) = (model.config.chunk_size, model.config.action_dim);
                let batch = batcher.observations(&[&observation], &self.device);
                let noise = sample_noise([1, h, a], rng, &self.device);
                (model.sample_actions(&batch, noise, &mut ForwardContext::eval()), h, a)
            }
            Backend::InternVla { model, tokenizer } => {
                let frames: Vec<_> = views
                    .iter()
                    .zip(&past)
                    .map(|(now, before)| match (now, before) {
                        (Some(now), Some(before)) => {
                            if (now.height, now.width) != (before.height, before.width) {
                                return Err(bad("a view's past and current images differ in size".into()));
                            }
                            Ok(Some(frames_tensor(&[before, now], &self.device)))
                        }
                        _ => Ok(None),
                    })
                    .collect::<Result<_, _>>()?;
                let (h, a) = (model.config.chunk_size, model.config.action_dim);
                let mut state = normalized;
                state.resize(model.config.state_dim, 0.0);
                let state = burn::tensor::Tensor::<1>::from_floats(state.as_slice(), &self.device);
                let observed = observe(model, tokenizer, &frames, &prompt, state, &self.device)
                    .map_err(|e| bad(e.to_string()))?;
                let noise = sample_noise([1, h, a], rng, &self.device);
                let steps = model.config.inference_steps;
                let sampled = model
                    .sample_actions(&observed.observation, noise, steps, &mut ForwardContext::eval())
                    .map_err(|e| bad(e.to_string()))?;
                (sampled.actions, h, a)
            }
        };
        let chunk: Vec<f32> = chunk.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 actions");
        let real = io.action_dim.min(a);
        let mut out = Vec::with_capacity(h * real);
        for step in 0..h {
            out.extend(io.action_to_robot(&chunk[step * a..step * a + real], &state));
        }
        Ok((vec![h, real], out))
    }

    /// A uint8 image, HWC or CHW (as LeRobot stores video frames): `image_size` square for
    /// the stand-in, any size up to 4096 for InternVLA-A1 (which resizes with pad).
    fn image(&self, a: &NdArray, key: &str, any_size: bool) -> Result<ViewImage, RequestError> {
        let s = self.io.image_size;
        if a.dtype != "|u1" {
            return Err(RequestError(format!("'{key}' has dtype {}, images must be uint8", a.dtype)));
        }
        let fits = |h: usize, w: usize| {
            if any_size {
                (1..=4096).contains(&h) && (1..=4096).contains(&w)
            } else {
                h == s && w == s
            }
        };
        if let [h, w, 3] = a.shape[..] {
            if fits(h, w) {
                return Ok(ViewImage { height: h, width: w, data: a.data.clone() });
            }
        }
        if let [3, h, w] = a.shape[..] {
            if fits(h, w) {
                let mut out = vec![0u8; h * w * 3];
                for c in 0..3 {
                    for p in 0..h * w {
                        out[p * 3 + c] = a.data[c * h * w + p];
                    }
                }
                return Ok(ViewImage { height: h, width: w, data: out });
            }
        }
        let expected = if any_size {
            "[H, W, 3] or [3, H, W] with 1 ≤ H, W ≤ 4096".to_string()
        } else {
            format!("[{s}, {s}, 3]")
        };
        Err(RequestError(format!(
            "'{key}' has shape {:?}, the policy expects {expected} (resize with openpi_client.image_tools.resize_with_pad)",
            a.shape
        )))
    }
}

/// `(frames, 3, H, W)` in `[0, 1]` from HWC bytes.
fn frames_tensor(images: &[&ViewImage], device: &Device) -> burn::tensor::Tensor<4> {
    let (h, w) = (images[0].height, images[0].width);
    let mut values = Vec::with_capacity(images.len() * 3 * h * w);
    for image in images {
        for c in 0..3 {
            values.extend((0..h * w).map(|p| image.data[p * 3 + c] as f32 / 255.0));
        }
    }
    burn::tensor::Tensor::from_data(burn::tensor::TensorData::new(values, [images.len(), 3, h, w]), device)
}
