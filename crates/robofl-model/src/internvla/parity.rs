//! The parity harness: read upstream-style inputs from a safetensors file, run one
//! training forward and one sampling from the given noise, and name every intermediate
//! the way `tests/reference/internvla/make_fixture.py` names upstream's.
//!
//! Inputs (documented in `docs/internvla.md`): `pixel_values` (F32), `image_grid_thw`
//! (I64), `lang_tokens` (I64), `lang_masks` and `img_masks` (BOOL or integer 0/1),
//! `state`, `actions`, `noise`, `time`, `sample_noise` (F32), and either `images` (F32
//! camera frames in `[0, 1]`, through the Cosmos encoder) or `gen_latents` (F32 Cosmos
//! latents).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use robofl_adapters::ForwardContext;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::model::{InputError, InternVlaA1, Observation};

#[derive(Debug, thiserror::Error)]
pub enum ParityError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: {reason}")]
    Format { file: PathBuf, reason: String },
    #[error("{file}: input '{name}': {reason}")]
    Input { file: PathBuf, name: String, reason: String },
    #[error("{file}: {source}")]
    Model { file: PathBuf, source: InputError },
}

/// A named output: f32 values or integer positions.
#[derive(Clone, Debug, PartialEq)]
pub enum Output {
    Float { shape: Vec<usize>, values: Vec<f32> },
    Int { shape: Vec<usize>, values: Vec<i64> },
}

impl Output {
    fn float<const D: usize>(t: &Tensor<D>) -> Self {
        let values = t.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor");
        Output::Float { shape: t.dims().to_vec(), values }
    }

    pub fn shape(&self) -> &[usize] {
        match self {
            Output::Float { shape, .. } | Output::Int { shape, .. } => shape,
        }
    }
}

struct Inputs<'a> {
    st: SafeTensors<'a>,
    file: &'a Path,
}

impl Inputs<'_> {
    fn error(&self, name: &str, reason: String) -> ParityError {
        ParityError::Input { file: self.file.to_path_buf(), name: name.to_string(), reason }
    }

    fn view(&self, name: &str, rank: usize) -> Result<TensorView<'_>, ParityError> {
        let view = self.st.tensor(name).map_err(|_| self.error(name, "is missing".into()))?;
        if view.shape().len() != rank {
            return Err(self.error(name, format!("has shape {:?}; expected rank {rank}", view.shape())));
        }
        Ok(view)
    }

    fn float<const D: usize>(&self, name: &str, device: &Device) -> Result<Tensor<D>, ParityError> {
        let view = self.view(name, D)?;
        if view.dtype() != Dtype::F32 {
            return Err(self.error(name, format!("has dtype {:?}; expected F32", view.dtype())));
        }
        let values: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        if values.iter().any(|v| !v.is_finite()) {
            return Err(self.error(name, "holds a non-finite value".into()));
        }
        let shape: [usize; D] = view.shape().try_into().expect("rank checked");
        Ok(Tensor::from_data(TensorData::new(values, shape), device))
    }

    fn ints(&self, name: &str, rank: usize) -> Result<(Vec<usize>, Vec<i64>), ParityError> {
        let view = self.view(name, rank)?;
        let d = view.data();
        let values: Vec<i64> = match view.dtype() {
            Dtype::I64 => {
                d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
            }
            Dtype::I32 => {
                d.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")) as i64).collect()
            }
            Dtype::BOOL | Dtype::U8 => d.iter().map(|&b| b as i64).collect(),
            other => {
                return Err(self.error(name, format!("has dtype {other:?}; expected an integer or BOOL")))
            }
        };
        Ok((view.shape().to_vec(), values))
    }

    fn rows<T: Copy>(shape: &[usize], values: &[T]) -> Vec<Vec<T>> {
        values.chunks(shape[1].max(1)).map(<[T]>::to_vec).collect()
    }

    fn flags(&self, name: &str) -> Result<Vec<Vec<bool>>, ParityError> {
        let (shape, values) = self.ints(name, 2)?;
        if values.iter().any(|&v| v != 0 && v != 1) {
            return Err(self.error(name, "must hold only 0/1 or booleans".into()));
        }
        let flags: Vec<bool> = values.iter().map(|&v| v == 1).collect();
        Ok(Self::rows(&shape, &flags))
    }
}

/// The harness's inputs: one observation batch, the training chunk with its noise and
/// time, and the noise sampling starts from.
pub struct ParityInputs {
    /// `gen_latents` holds a placeholder when only `images` is given ([`run`] encodes them).
    pub observation: Observation,
    /// Camera frames `(B, views, 3, 3, H, W)` in `[0, 1]`, for the Cosmos encoder.
    pub images: Option<Tensor<6>>,
    pub actions: Tensor<3>,
    pub noise: Tensor<3>,
    pub time: Vec<f32>,
    pub sample_noise: Tensor<3>,
}

/// Reads the documented inputs from a safetensors file.
pub fn read_inputs(inputs_file: &Path, device: &Device) -> Result<ParityInputs, ParityError> {
    let bytes = std::fs::read(inputs_file)
        .map_err(|source| ParityError::Io { file: inputs_file.to_path_buf(), source })?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| ParityError::Format {
        file: inputs_file.to_path_buf(),
        reason: format!("not a safetensors file: {e}"),
    })?;
    let inputs = Inputs { st, file: inputs_file };
    let names: Vec<String> = inputs.st.names().into_iter().map(str::to_string).collect();
    let has = |name: &str| names.iter().any(|n| n == name);
    let (grid_shape, grid_values) = inputs.ints("image_grid_thw", 2)?;
    if grid_shape[1] != 3 || grid_values.iter().any(|&v| !(1..=1 << 16).contains(&v)) {
        return Err(inputs.error("image_grid_thw", "must be (images, 3) of positive (t, h, w)".into()));
    }
    let image_grids = grid_values.chunks(3).map(|g| [g[0] as usize, g[1] as usize, g[2] as usize]).collect();
    let (token_shape, token_values) = inputs.ints("lang_tokens", 2)?;
    let time_tensor: Tensor<1> = inputs.float("time", device)?;
    let observation = Observation {
        pixel_values: inputs.float("pixel_values", device)?,
        image_grids,
        lang_tokens: Inputs::rows(&token_shape, &token_values),
        lang_masks: inputs.flags("lang_masks")?,
        view_masks: inputs.flags("img_masks")?,
        gen_latents: if !has("gen_latents") && has("images") {
            Tensor::zeros([1, 1, 1, 1, 1, 1], device)
        } else {
            inputs.float("gen_latents", device)?
        },
        state: inputs.float("state", device)?,
    };
    let images = if has("images") { Some(inputs.float("images", device)?) } else { None };
    Ok(ParityInputs {
        observation,
        images,
        actions: inputs.float("actions", device)?,
        noise: inputs.float("noise", device)?,
        time: time_tensor.to_data().try_to_vec::<f32>().expect("f32"),
        sample_noise: inputs.float("sample_noise", device)?,
    })
}

/// Runs the harness on `inputs_file` and returns the named intermediates.
pub fn run(
    model: &InternVlaA1,
    inputs_file: &Path,
    device: &Device,
) -> Result<BTreeMap<String, Output>, ParityError> {
    let ParityInputs { observation: mut obs, images, actions, noise, time, sample_noise } =
        read_inputs(inputs_file, device)?;
    let model_error = |source| ParityError::Model { file: inputs_file.to_path_buf(), source };
    let mut latents = None;
    // Images go through the Cosmos encoder when the model has it; given latents are used
    // otherwise (or when the file has no images).
    if let Some(images) = images.filter(|_| model.cosmos.is_some()) {
        obs.gen_latents = model.cosmos_latents(images).map_err(model_error)?;
        latents = Some(obs.gen_latents.clone());
    }
    let mut ctx = ForwardContext::eval();
    let pass = model.training_pass(&obs, actions, noise, &time, &mut ctx).map_err(model_error)?;
    let sampled = model
        .sample_actions(&obs, sample_noise, model.config.inference_steps, &mut ctx)
        .map_err(model_error)?;

    let mut out = BTreeMap::new();
    if let Some(latents) = latents {
        out.insert("cosmos.latents".to_string(), Output::float(&latents));
    }
    out.insert("vision.features".to_string(), Output::float(&pass.vision_tokens));
    for (i, d) in pass.deepstack.iter().enumerate() {
        out.insert(format!("vision.deepstack.{i}"), Output::float(d));
    }
    let paths = ["und", "gen", "act"];
    for (name, e) in paths.iter().zip(&pass.embeds) {
        out.insert(format!("train.embeds.{name}"), Output::float(e));
    }
    for (l, layer) in pass.layers.iter().enumerate() {
        for (name, h) in paths.iter().zip(layer) {
            out.insert(format!("train.layers.{l}.{name}"), Output::float(h));
        }
    }
    for (name, f) in paths.iter().zip(&pass.finals) {
        out.insert(format!("train.final.{name}"), Output::float(f));
    }
    let p = &pass.positions;
    out.insert(
        "train.position_ids".to_string(),
        Output::Int { shape: vec![3, p.batch, p.len], values: p.ids.clone() },
    );
    out.insert("train.velocity".to_string(), Output::float(&pass.velocity));
    out.insert("train.loss_action".to_string(), Output::float(&pass.action_loss));
    out.insert("train.pred_latents".to_string(), Output::float(&pass.predicted_latents));
    out.insert("train.loss_gen".to_string(), Output::float(&pass.gen_loss));
    out.insert("sample.actions".to_string(), Output::float(&sampled.actions));
    for (k, v) in sampled.velocities.iter().enumerate() {
        out.insert(format!("sample.velocity.{k}"), Output::float(v));
    }
    Ok(out)
}

/// The outputs as safetensors bytes (F32 and I64 tensors, sorted names).
pub fn to_bytes(outputs: &BTreeMap<String, Output>) -> Result<Vec<u8>, String> {
    let encoded: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = outputs
        .iter()
        .map(|(k, o)| match o {
            Output::Float { shape, values } => {
                (k.clone(), Dtype::F32, shape.clone(), values.iter().flat_map(|v| v.to_le_bytes()).collect())
            }
            Output::Int { shape, values } => {
                (k.clone(), Dtype::I64, shape.clone(), values.iter().flat_map(|v| v.to_le_bytes()).collect())
            }
        })
        .collect();
    let mut views = Vec::with_capacity(encoded.len());
    for (k, dtype, shape, data) in &encoded {
        views.push((
            k.clone(),
            TensorView::new(*dtype, shape.clone(), data).map_err(|e| format!("{k}: {e}"))?,
        ));
    }
    safetensors::serialize(views, None).map_err(|e| e.to_string())
}

/// Reads a file of named outputs (the parity fixture's `expected.safetensors`).
pub fn read_outputs(file: &Path) -> Result<BTreeMap<String, Output>, ParityError> {
    let bytes = std::fs::read(file).map_err(|source| ParityError::Io { file: file.to_path_buf(), source })?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| ParityError::Format {
        file: file.to_path_buf(),
        reason: format!("not a safetensors file: {e}"),
    })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let shape = view.shape().to_vec();
        let d = view.data();
        let output = match view.dtype() {
            Dtype::F32 => Output::Float {
                shape,
                values: d
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                    .collect(),
            },
            Dtype::I64 => Output::Int {
                shape,
                values: d
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                    .collect(),
            },
            other => {
                return Err(ParityError::Format {
                    file: file.to_path_buf(),
                    reason: format!("output '{name}' has dtype {other:?}"),
                })
            }
        };
        out.insert(name, output);
    }
    Ok(out)
}

/// `max |ours − upstream| / max |upstream|`: the parity measure, per tensor.
pub fn relative_error(ours: &[f32], upstream: &[f32]) -> f32 {
    let scale = upstream.iter().fold(0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
    let diff = ours.iter().zip(upstream).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    diff / scale
}
