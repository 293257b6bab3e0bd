//! Host-side batching: frames of the data layer become the model's input tensors.
//!
//! Also home of the frozen image tokenizer of the generation path — the stand-in for the
//! Cosmos tokenizer: each view is cut into a `g × g` grid of cells, each cell average-
//! pooled to `4 × 4 × 3` values in `[−1, 1]`, and projected by a fixed random matrix
//! (seeded, never trained) to `latent_dim` values through `tanh`.

use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robofl_data::{InstructionTokenizer, Observation, TrainingFrame};

use crate::config::ModelConfig;

/// Pooled features per latent cell: 4 × 4 pixels × RGB.
const CELL_FEATURES: usize = 4 * 4 * 3;

#[derive(Clone, Debug)]
pub struct FrozenImageTokenizer {
    grid: usize,
    latent_dim: usize,
    /// `(CELL_FEATURES, latent_dim)`, row-major.
    projection: Vec<f32>,
}

impl FrozenImageTokenizer {
    /// The tokenizer is part of the frozen backbone; its seed is fixed so every model of a
    /// config shares it.
    pub fn new(config: &ModelConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(0xC05_305);
        let scale = (3.0 / CELL_FEATURES as f32).sqrt();
        let projection =
            (0..CELL_FEATURES * config.latent_dim).map(|_| rng.gen_range(-scale..scale)).collect();
        FrozenImageTokenizer { grid: config.latent_grid, latent_dim: config.latent_dim, projection }
    }

    /// Latents of one `size × size × 3` image: `grid² × latent_dim` values.
    pub fn encode(&self, image: &[u8], size: usize) -> Vec<f32> {
        let cell = size / self.grid;
        let pool = cell / 4;
        let mut out = Vec::with_capacity(self.grid * self.grid * self.latent_dim);
        let mut feats = [0f32; CELL_FEATURES];
        for gy in 0..self.grid {
            for gx in 0..self.grid {
                for py in 0..4 {
                    for px in 0..4 {
                        let mut acc = [0f32; 3];
                        for y in 0..pool {
                            for x in 0..pool {
                                let row = gy * cell + py * pool + y;
                                let col = gx * cell + px * pool + x;
                                let o = (row * size + col) * 3;
                                for c in 0..3 {
                                    acc[c] += image[o + c] as f32;
                                }
                            }
                        }
                        for c in 0..3 {
                            feats[(py * 4 + px) * 3 + c] = acc[c] / (pool * pool) as f32 / 127.5 - 1.0;
                        }
                    }
                }
                for j in 0..self.latent_dim {
                    let s: f32 =
                        (0..CELL_FEATURES).map(|i| feats[i] * self.projection[i * self.latent_dim + j]).sum();
                    out.push(s.tanh());
                }
            }
        }
        out
    }
}

/// The model's inputs for B samples. Layout (token order is the mask order):
/// U = instruction tokens, then the patches of view 0, view 1, …;
/// G = latents of (past, current) × view; A = state token, then the H action tokens.
#[derive(Clone, Debug)]
pub struct ObservationBatch {
    pub batch: usize,
    /// `(B, L)` token ids.
    pub token_ids: Tensor<2, Int>,
    /// `(B, V·P, 3·p²)` patch pixels in `[−1, 1]`, zero for masked views.
    pub patches: Tensor<3>,
    /// `(B, 2·V·g², latent_dim)`: past then current frame latents per view.
    pub gen_latents: Tensor<3>,
    /// `(B, state_dim)`.
    pub state: Tensor<2>,
    /// Validity of U tokens `(B)(T_u)` and of G tokens `(B)(T_g)`.
    pub und_valid: Vec<Vec<bool>>,
    pub gen_valid: Vec<Vec<bool>>,
    /// View-slot validity `(B)(V)`.
    pub view_valid: Vec<Vec<bool>>,
}

impl ObservationBatch {
    /// Samples `range` of the batch (a shard).
    pub fn rows(&self, range: std::ops::Range<usize>) -> ObservationBatch {
        let (start, len) = (range.start, range.len());
        ObservationBatch {
            batch: len,
            token_ids: self.token_ids.clone().narrow(0, start, len),
            patches: self.patches.clone().narrow(0, start, len),
            gen_latents: self.gen_latents.clone().narrow(0, start, len),
            state: self.state.clone().narrow(0, start, len),
            und_valid: self.und_valid[range.clone()].to_vec(),
            gen_valid: self.gen_valid[range.clone()].to_vec(),
            view_valid: self.view_valid[range].to_vec(),
        }
    }
}

/// Training targets on top of the observations.
#[derive(Clone, Debug)]
pub struct TrainingBatch {
    pub obs: ObservationBatch,
    /// `(B, H, A)` demonstrated chunk, zero-padded.
    pub actions: Tensor<3>,
    /// `(B, H, A)`: 1 on real action dimensions of non-padded steps.
    pub action_mask: Tensor<3>,
    /// `(B, V·g², latent_dim)`: future-frame latents per view.
    pub future_latents: Tensor<3>,
    /// `(B, V·g², latent_dim)`: 1 on latents of valid views.
    pub future_mask: Tensor<3>,
    /// How many entries of `action_mask` and of `future_mask` are 1 (known on the host, so
    /// that a shard of a batch can be normalized by the whole batch's counts).
    pub valid_actions: usize,
    pub valid_future: usize,
}

pub struct Batcher {
    pub config: ModelConfig,
    pub tokenizer: InstructionTokenizer,
    pub image_tokenizer: FrozenImageTokenizer,
    /// Real action dimensions (the rest is width padding).
    pub real_action_dims: usize,
}

impl Batcher {
    pub fn new(config: &ModelConfig, real_action_dims: usize) -> Self {
        Batcher {
            config: config.clone(),
            tokenizer: InstructionTokenizer::new(config.vocab_size, config.max_instruction_tokens),
            image_tokenizer: FrozenImageTokenizer::new(config),
            real_action_dims: real_action_dims.min(config.action_dim),
        }
    }

    fn patchify(&self, image: &[u8], out: &mut Vec<f32>) {
        let (s, p) = (self.config.image_size, self.config.patch_size);
        let n = s / p;
        for py in 0..n {
            for px in 0..n {
                for y in 0..p {
                    for x in 0..p {
                        let o = ((py * p + y) * s + px * p + x) * 3;
                        out.extend(image[o..o + 3].iter().map(|&v| v as f32 / 127.5 - 1.0));
                    }
                }
            }
        }
    }

    fn latents(&self, views: &[Option<Vec<u8>>], out: &mut Vec<f32>) {
        let per_view = self.config.latents_per_view() * self.config.latent_dim;
        for v in views {
            match v {
                Some(img) => out.extend(self.image_tokenizer.encode(img, self.config.image_size)),
                None => out.extend(std::iter::repeat_n(0.0, per_view)),
            }
        }
    }

    pub fn observations(&self, obs: &[&Observation], device: &Device) -> ObservationBatch {
        let c = &self.config;
        let b = obs.len();
        let (nv, pv, lv) = (c.num_views(), c.patches_per_view(), c.latents_per_view());
        let patch_feats = 3 * c.patch_size * c.patch_size;
        let mut ids = Vec::with_capacity(b * c.max_instruction_tokens);
        let mut patches = Vec::with_capacity(b * nv * pv * patch_feats);
        let mut latents = Vec::with_capacity(b * 2 * nv * lv * c.latent_dim);
        let mut state = Vec::with_capacity(b * c.state_dim);
        let (mut und_valid, mut gen_valid, mut view_valid) = (Vec::new(), Vec::new(), Vec::new());
        for o in obs {
            assert_eq!(o.views.len(), nv, "observation view slots must match the model config");
            let tokens = self.tokenizer.encode(&o.instruction);
            ids.extend(tokens.ids.iter().map(|&i| i as i64));
            let views: Vec<bool> = o.views.iter().map(Option::is_some).collect();
            let mut u = tokens.valid.clone();
            for (slot, img) in o.views.iter().enumerate() {
                match img {
                    Some(img) => self.patchify(img, &mut patches),
                    None => patches.extend(std::iter::repeat_n(0.0, pv * patch_feats)),
                }
                u.extend(std::iter::repeat_n(views[slot], pv));
            }
            self.latents(&o.past_views, &mut latents);
            self.latents(&o.views, &mut latents);
            let mut g = Vec::with_capacity(2 * nv * lv);
            for _frame in 0..2 {
                for &ok in &views {
                    g.extend(std::iter::repeat_n(ok, lv));
                }
            }
            state.extend(o.state.iter().copied().take(c.state_dim));
            state.extend(std::iter::repeat_n(0.0, c.state_dim.saturating_sub(o.state.len())));
            und_valid.push(u);
            gen_valid.push(g);
            view_valid.push(views);
        }
        ObservationBatch {
            batch: b,
            token_ids: Tensor::from_data(TensorData::new(ids, [b, c.max_instruction_tokens]), device),
            patches: Tensor::from_data(TensorData::new(patches, [b, nv * pv, patch_feats]), device),
            gen_latents: Tensor::from_data(TensorData::new(latents, [b, 2 * nv * lv, c.latent_dim]), device),
            state: Tensor::from_data(TensorData::new(state, [b, c.state_dim]), device),
            und_valid,
            gen_valid,
            view_valid,
        }
    }

    pub fn training(&self, frames: &[&TrainingFrame], device: &Device) -> TrainingBatch {
        let c = &self.config;
        let b = frames.len();
        let obs: Vec<&Observation> = frames.iter().map(|f| &f.observation).collect();
        let obs = self.observations(&obs, device);
        let (h, a) = (c.chunk_size, c.action_dim);
        let mut actions = Vec::with_capacity(b * h * a);
        let mut mask = Vec::with_capacity(b * h * a);
        let mut future = Vec::new();
        let mut future_mask = Vec::new();
        let per_view = c.latents_per_view() * c.latent_dim;
        for f in frames {
            assert_eq!(f.actions.len(), h * a, "frame chunk must match the model config");
            actions.extend_from_slice(&f.actions);
            for step in 0..h {
                for dim in 0..a {
                    mask.push(if f.action_valid[step] && dim < self.real_action_dims { 1.0 } else { 0.0 });
                }
            }
            self.latents(&f.future_views, &mut future);
            for v in &f.future_views {
                future_mask.extend(std::iter::repeat_n(if v.is_some() { 1.0 } else { 0.0 }, per_view));
            }
        }
        let g = c.num_views() * c.latents_per_view();
        let ones = |m: &[f32]| m.iter().filter(|v| **v > 0.0).count();
        let (valid_actions, valid_future) = (ones(&mask), ones(&future_mask));
        TrainingBatch {
            obs,
            actions: Tensor::from_data(TensorData::new(actions, [b, h, a]), device),
            action_mask: Tensor::from_data(TensorData::new(mask, [b, h, a]), device),
            future_latents: Tensor::from_data(TensorData::new(future, [b, g, c.latent_dim]), device),
            future_mask: Tensor::from_data(TensorData::new(future_mask, [b, g, c.latent_dim]), device),
            valid_actions,
            valid_future,
        }
    }
}
