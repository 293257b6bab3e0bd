//! A checkpoint as a policy: observation map in, action chunk out, under the
//! checkpoint's [`PolicyIo`] (keys, image size, normalization, delta actions). Two
//! models: the stand-in ([`WorldActionModel`], a robofl base checkpoint) and the real
//! InternVLA-A1 ([`InternVlaA1`], an upstream checkpoint directory).

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use robofl_adapters::ForwardContext;
use robofl_data::io::PolicyIo;
use robofl_data::{FrameSpec, Observation};
use robofl_model::batch::Batcher;
use robofl_model::checkpoint::{self, ADAPTER_FILE, BASE_FILE};
use robofl_model::flow_matching::{sample_noise, sample_noise_values};
use robofl_model::internvla::observation::observe;
use robofl_model::internvla::prompt::PromptTokenizer;
use robofl_model::internvla::{checkpoint as upstream, peft, InternVlaA1};
use robofl_model::{ModelConfig, WorldActionModel};

use crate::msgpack_numpy::map;
use crate::request::{past_key, ParsedRequest, RequestError, RequestReader, ViewHistory, ViewImage};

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

/// An action chunk: its shape `[H, action_dim]` and its values, row-major, robot units.
pub type ActionChunk = (Vec<usize>, Vec<f32>);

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

/// A contract read from a file must fit the model it is served with: one image key per
/// view slot, widths no wider than the model's (a mismatch would otherwise reach the
/// model's shape checks inside the inference thread). The stand-in also needs the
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

    /// The metadata frame: everything a client needs to build observations.
    pub fn metadata(&self) -> Value {
        let io = &self.io;
        let keys = |past: bool| {
            Value::Array(
                io.image_keys
                    .iter()
                    .flatten()
                    .map(|k| Value::String(if past { past_key(k) } else { k.clone() }.into()))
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

    /// How requests are read under this policy's contract.
    pub fn reader(&self) -> RequestReader {
        RequestReader {
            io: self.io.clone(),
            any_image_size: matches!(self.backend, Backend::InternVla { .. }),
        }
    }

    /// A second copy to serve from another thread: the stand-in's weights are shared
    /// read-only tensors; InternVLA-A1 has none (its weights fill memory once).
    pub fn replica(&self) -> Option<ServedPolicy> {
        match &self.backend {
            Backend::StandIn { model, spec, .. } => {
                let batcher = Batcher::new(&model.config, self.io.action_dim);
                let backend =
                    Backend::StandIn { model: model.clone(), spec: spec.clone(), batcher: Box::new(batcher) };
                Some(ServedPolicy {
                    backend,
                    io: self.io.clone(),
                    device: self.device.clone(),
                    checkpoint: self.checkpoint.clone(),
                })
            }
            Backend::InternVla { .. } => None,
        }
    }

    /// Requests answered together at most (the stand-in samples a batch in one forward;
    /// InternVLA-A1 one request at a time).
    pub fn batch_capacity(&self) -> usize {
        match self.backend {
            Backend::StandIn { .. } => usize::MAX,
            Backend::InternVla { .. } => 1,
        }
    }

    /// One observation in, one action chunk (`H × action_dim`, robot units) out.
    pub fn infer(
        &self,
        request: &Value,
        history: &mut ViewHistory,
        rng: &mut ChaCha8Rng,
    ) -> Result<ActionChunk, RequestError> {
        let parsed = self.reader().read(request, history)?;
        let mut answers = self.infer_batch(&[&parsed], std::slice::from_mut(rng));
        answers.pop().unwrap_or_else(|| Err(RequestError("no answer was produced".into())))
    }

    /// Read requests in, one action chunk (`H × action_dim`, robot units) out per request,
    /// in order. Request `i`'s flow-matching noise comes from `rngs[i]`, drawn as if it
    /// were sampled alone: a request's actions do not depend on what it was batched with.
    pub fn infer_batch(
        &self,
        requests: &[&ParsedRequest],
        rngs: &mut [ChaCha8Rng],
    ) -> Vec<Result<ActionChunk, RequestError>> {
        if requests.is_empty() || requests.len() != rngs.len() {
            let reason = format!("{} requests with {} noise generators", requests.len(), rngs.len());
            return requests.iter().map(|_| Err(RequestError(reason.clone()))).collect();
        }
        let (h, a) = (self.model_config().chunk_size, self.model_config().action_dim);
        let chunks: Vec<Result<Vec<f32>, RequestError>> = match &self.backend {
            Backend::StandIn { model, spec, batcher } => {
                let bytes =
                    |v: &[Option<ViewImage>]| v.iter().map(|i| i.as_ref().map(|i| i.data.clone())).collect();
                let observations: Vec<Observation> = requests
                    .iter()
                    .map(|r| Observation {
                        instruction: r.prompt.clone(),
                        views: bytes(&r.views),
                        past_views: bytes(&r.past_views),
                        state: spec.pad(&r.state),
                    })
                    .collect();
                let batch = batcher.observations(&observations.iter().collect::<Vec<_>>(), &self.device);
                let noise: Vec<f32> =
                    rngs.iter_mut().flat_map(|rng| sample_noise_values(h * a, rng)).collect();
                let noise = burn::tensor::Tensor::from_data(
                    burn::tensor::TensorData::new(noise, [requests.len(), h, a]),
                    &self.device,
                );
                let sampled = model.sample_actions(&batch, noise, &mut ForwardContext::eval());
                let values = f32_values(sampled);
                values.chunks(h * a).map(|c| Ok(c.to_vec())).collect()
            }
            Backend::InternVla { model, tokenizer } => requests
                .iter()
                .zip(rngs.iter_mut())
                .map(|(r, rng)| {
                    let frames: Vec<_> = r
                        .views
                        .iter()
                        .zip(&r.past_views)
                        .map(|(now, before)| match (now, before) {
                            (Some(now), Some(before)) => Some(frames_tensor(&[before, now], &self.device)),
                            _ => None,
                        })
                        .collect();
                    let mut state = r.state.clone();
                    state.resize(model.config.state_dim, 0.0);
                    let state = burn::tensor::Tensor::<1>::from_floats(state.as_slice(), &self.device);
                    let observed = observe(model, tokenizer, &frames, &r.prompt, state, &self.device)
                        .map_err(|e| RequestError(e.to_string()))?;
                    let noise = sample_noise([1, h, a], rng, &self.device);
                    let steps = model.config.inference_steps;
                    let sampled = model
                        .sample_actions(&observed.observation, noise, steps, &mut ForwardContext::eval())
                        .map_err(|e| RequestError(e.to_string()))?;
                    Ok(f32_values(sampled.actions))
                })
                .collect(),
        };
        let real = self.io.action_dim.min(a);
        chunks
            .into_iter()
            .zip(requests)
            .map(|(chunk, r)| {
                let chunk = chunk?;
                let mut out = Vec::with_capacity(h * real);
                for step in 0..h {
                    out.extend(self.io.action_to_robot(&chunk[step * a..step * a + real], &r.raw_state));
                }
                Ok((vec![h, real], out))
            })
            .collect()
    }
}

/// A tensor's values as f32 (the model's outputs are f32).
fn f32_values(t: burn::tensor::Tensor<3>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default()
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
