//! The InternVLA-A1 policy (upstream `QwenA1`): embeddings of the three paths, the joint
//! training forward with both losses, and prefix-cached flow-matching sampling.

use burn::module::{Module, Param};
use burn::tensor::{activation, Device, Int, Tensor, TensorData};
use robofl_adapters::{AdaptedLinear, AdapterKind, Dense, ForwardContext, ModulePath, PathKind};

use super::cosmos::CosmosEncoder;
use super::inputs::shape_error;
pub use super::inputs::{InputError, Observation};
use super::masks::{attention_bias, SegmentMask};
use super::rope::{rope_index, MropePositions, VisionTokens};
use super::vision::VisionTower;
use super::BackboneConfig;
use crate::config::ModelConfig;
use crate::flow_matching;
use crate::mot::{LayerKv, MotLayer};
use crate::norm::{LayerNorm, RmsNorm};

/// The token upstream numbers generation and action tokens as when it runs Qwen3-VL's
/// position rule over the whole training sequence.
const PLACEHOLDER_TOKEN: i64 = 777;
/// `cosmos_out_layer_norm` is a default `nn.LayerNorm`.
const COSMOS_NORM_EPS: f64 = 1e-5;

/// A transposed convolution whose kernel equals its stride: each input pixel paints one
/// `s × s` block of the output.
#[derive(Module, Debug)]
pub struct StridedUpsample {
    /// `(in, out, s, s)`, upstream's `ConvTranspose2d` layout.
    pub weight: Param<Tensor<4>>,
    pub bias: Param<Tensor<1>>,
}

#[derive(Module, Debug)]
pub struct InternVlaA1 {
    pub vision: VisionTower,
    /// The frozen Cosmos encoder, when the config has `[backbone.cosmos]`.
    pub cosmos: Option<CosmosEncoder>,
    /// `(vocab, und.hidden)`, tied with upstream's `lm_head`.
    pub embed_tokens: Param<Tensor<2>>,
    pub layers: Vec<MotLayer>,
    pub und_norm: RmsNorm,
    pub gen_norm: RmsNorm,
    pub act_norm: RmsNorm,
    /// 1 × 1 convolution from the Cosmos latent channels to the generation width.
    pub cosmos_in_proj: Dense,
    /// `s × s`, stride `s` convolution, flattened to `(gen, gen · s · s)`.
    pub downsample_conv: Dense,
    pub upsample_conv: StridedUpsample,
    pub cosmos_out_layer_norm: LayerNorm,
    pub cosmos_out_proj: Dense,
    pub state_proj: AdaptedLinear,
    pub action_in_proj: Dense,
    pub action_time_mlp_in: Dense,
    pub action_time_mlp_out: Dense,
    pub action_out_proj: Dense,
    #[module(skip)]
    pub config: ModelConfig,
    #[module(skip)]
    pub backbone: BackboneConfig,
}

/// Everything the training forward computes, for parity checks and the losses.
pub struct TrainingPass {
    pub vision_tokens: Tensor<2>,
    pub deepstack: Vec<Tensor<2>>,
    pub positions: MropePositions,
    /// Input embeddings of the three paths.
    pub embeds: [Tensor<3>; 3],
    /// Each layer's outputs of the three paths (before the final norms).
    pub layers: Vec<[Tensor<3>; 3]>,
    /// The three paths after their final norms.
    pub finals: [Tensor<3>; 3],
    /// `v_θ(x_t, t)`, `(B, H, A)`.
    pub velocity: Tensor<3>,
    /// `(v − u)²` per element, `(B, H, A)`.
    pub action_loss: Tensor<3>,
    /// Predicted future-frame latents `(B, views, C, H, W)`.
    pub predicted_latents: Tensor<5>,
    /// MSE to the future frame's latents over present views.
    pub gen_loss: Tensor<1>,
}

/// A sampled chunk and the velocity of every Euler step.
pub struct Sampled {
    pub actions: Tensor<3>,
    pub velocities: Vec<Tensor<3>>,
}

impl InternVlaA1 {
    /// A model of `config`'s shape with zero base weights (a checkpoint overwrites them)
    /// and fresh adapters of `adapters` (seeded).
    pub fn new(
        config: &ModelConfig,
        adapters: &AdapterKind,
        seed: u64,
        device: &Device,
    ) -> Result<Self, InputError> {
        let backbone = config.backbone.clone().ok_or(InputError::NoBackbone)?;
        let (du, dg, da) = (config.und.hidden, config.gen.hidden, config.act.hidden);
        let s = backbone.scale_factor;
        Ok(InternVlaA1 {
            vision: VisionTower::new(&backbone.vision, du, device),
            cosmos: backbone.cosmos.as_ref().map(|c| CosmosEncoder::new(c, device)),
            embed_tokens: robofl_adapters::dense::lazy_zeros([config.vocab_size, du], device),
            layers: (0..config.num_layers)
                .map(|l| MotLayer::new(config, l, adapters, seed, device))
                .collect(),
            und_norm: RmsNorm::new(du, config.rms_eps, device),
            gen_norm: RmsNorm::new(dg, config.rms_eps, device),
            act_norm: RmsNorm::new(da, config.rms_eps, device),
            cosmos_in_proj: Dense::zeros(config.latent_dim, dg, true, device),
            downsample_conv: Dense::zeros(dg * s * s, dg, true, device),
            upsample_conv: StridedUpsample {
                weight: Param::from_tensor(Tensor::zeros([dg, dg, s, s], device)),
                bias: Param::from_tensor(Tensor::zeros([dg], device)),
            },
            cosmos_out_layer_norm: LayerNorm::new(dg, COSMOS_NORM_EPS, device),
            cosmos_out_proj: Dense::zeros(dg, config.latent_dim, true, device),
            state_proj: AdaptedLinear::new(
                ModulePath::StateProj,
                config.state_dim,
                da,
                true,
                adapters,
                seed,
                device,
            ),
            action_in_proj: Dense::zeros(config.action_dim, da, true, device),
            action_time_mlp_in: Dense::zeros(2 * da, da, true, device),
            action_time_mlp_out: Dense::zeros(da, da, true, device),
            action_out_proj: Dense::zeros(da, config.action_dim, true, device),
            config: config.clone(),
            backbone,
        })
    }

    /// Every adapted projection: the joint layers' q/k/v/o and gate/up/down of each path,
    /// then the state projection.
    pub fn adapted_linears_mut(&mut self) -> Vec<&mut AdaptedLinear> {
        let mut out: Vec<&mut AdaptedLinear> =
            self.layers.iter_mut().flat_map(|l| l.blocks_mut()).flat_map(|b| b.projections_mut()).collect();
        out.push(&mut self.state_proj);
        out
    }

    /// Replace every adapter by a fresh one of `kind` (base weights untouched).
    pub fn with_adapters(mut self, kind: &AdapterKind, seed: u64) -> Self {
        let device = self.embed_tokens.val().device();
        for linear in self.adapted_linears_mut() {
            linear.attach(kind, seed, &device);
        }
        self
    }

    /// Gradients on exactly what `scope` trains (LoRA factors and the action head for
    /// adaptation).
    pub fn with_scope(self, scope: crate::model::TrainScope) -> Self {
        scope.apply(self)
    }

    /// Upstream's training loss: the action loss averaged over the first `action_dims`
    /// (unpadded) dimensions, plus `gen_loss_weight` times the generation loss.
    pub fn loss(&self, pass: &TrainingPass, action_dims: usize) -> Tensor<1> {
        let [b, h, a] = pass.action_loss.dims();
        let dims = action_dims.clamp(1, a);
        let action = pass.action_loss.clone().narrow(2, 0, dims).sum().div_scalar((b * h * dims) as f32);
        action + pass.gen_loss.clone().mul_scalar(self.backbone.gen_loss_weight)
    }

    fn special_tokens(&self) -> VisionTokens {
        VisionTokens {
            image: self.backbone.image_token_id as i64,
            video: self.backbone.video_token_id as i64,
            vision_start: self.backbone.vision_start_token_id as i64,
        }
    }

    /// Generation latents `(B, views, frames, C, s, s)` of camera frames
    /// `(B, views, frames, 3, H, W)` with values in `[0, 1]`, through the Cosmos encoder
    /// (upstream `get_cosmos_features`).
    pub fn cosmos_latents(&self, images: Tensor<6>) -> Result<Tensor<6>, InputError> {
        let Some(cosmos) = &self.cosmos else {
            return Err(shape_error(
                "images",
                "the model config has no [backbone.cosmos]: give gen_latents".into(),
            ));
        };
        let [b, v, t, c, h, w] = images.dims();
        if c != 3 || h == 0 || w == 0 || b == 0 || v == 0 || t == 0 {
            return Err(shape_error(
                "images",
                format!("is ({b}, {v}, {t}, {c}, {h}, {w}); expected (B, views, frames, 3, H, W)"),
            ));
        }
        let latents = cosmos.encode(images.reshape([b * v * t, 3, h, w]));
        let [_, z, s1, s2] = latents.dims();
        Ok(latents.reshape([b, v, t, z, s1, s2]))
    }

    /// Understanding path: token embeddings with every image token replaced, in order, by
    /// the vision tower's merged patches.
    fn embed_prefix(&self, obs: &Observation) -> (Tensor<3>, SegmentMask, super::vision::VisionFeatures) {
        let features = self.vision.forward(obs.pixel_values.clone(), &obs.image_grids);
        let image = self.backbone.image_token_id as i64;
        let (b, len) = (obs.lang_tokens.len(), obs.lang_tokens[0].len());
        let tokens = b * len;
        // Rows of the prompt's own embeddings (image tokens look up row 0, replaced below),
        // then the vision features after them: only these rows are gathered, never the
        // whole vocabulary table, which may be stored narrower than the model computes.
        let mut text_ids = Vec::with_capacity(tokens);
        let mut index = Vec::with_capacity(tokens);
        let mut next_image = tokens as i64;
        for (position, &t) in obs.lang_tokens.iter().flatten().enumerate() {
            if t == image {
                text_ids.push(0);
                index.push(next_image);
                next_image += 1;
            } else {
                text_ids.push(t);
                index.push(position as i64);
            }
        }
        let device = obs.pixel_values.device();
        let int = |values: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(values, [tokens]), &device);
        let text = self.embed_tokens.val().select(0, int(text_ids)).cast(features.tokens.dtype());
        let rows = Tensor::cat(vec![text, features.tokens.clone()], 0);
        let embeds = rows.select(0, int(index)).reshape([b, len, self.config.und.hidden]);
        let mask = SegmentMask::new(obs.lang_masks.clone(), vec![false; len]);
        (embeds, mask, features)
    }

    /// Generation path: Cosmos latents of the observed frames through `cosmos_in_proj` and
    /// the strided down-sampling convolution, tokens ordered (view, frame, row, column).
    fn embed_middle(&self, obs: &Observation) -> (Tensor<3>, SegmentMask) {
        let [b, views, _, channels, h, w] = obs.gen_latents.dims();
        let s = self.backbone.scale_factor;
        let dg = self.config.gen.hidden;
        let (gh, gw) = (h / s, w / s);
        let observed = obs.gen_latents.clone().narrow(2, 0, 2);
        let n = b * views * 2;
        let pixels = observed.reshape([n, channels, h, w]).permute([0, 2, 3, 1]);
        let projected = self.cosmos_in_proj.forward(pixels);
        let blocks = projected
            .reshape([n, gh, s, gw, s, dg])
            .permute([0, 1, 3, 5, 2, 4])
            .reshape([n * gh * gw, dg * s * s]);
        let tokens = self.downsample_conv.forward(blocks).reshape([b, views * 2 * gh * gw, dg]);
        let per_view = 2 * gh * gw;
        let pad = obs
            .view_masks
            .iter()
            .map(|row| row.iter().flat_map(|&seen| std::iter::repeat_n(seen, per_view)).collect())
            .collect();
        let mut block_start = vec![false; views * per_view];
        block_start[0] = true;
        (tokens, SegmentMask::new(pad, block_start))
    }

    /// Action path: the state token, then the noisy chunk fused with the flow time.
    fn embed_suffix(
        &self,
        state: Tensor<2>,
        x_t: Tensor<3>,
        time: &[f32],
        ctx: &mut ForwardContext,
    ) -> (Tensor<3>, SegmentMask) {
        let [b, h, _] = x_t.dims();
        let da = self.config.act.hidden;
        let state_token = self.state_proj.forward(state.unsqueeze_dim::<3>(1), ctx);
        let actions = self.action_in_proj.forward(x_t.clone());
        let embedding =
            flow_matching::time_embedding(time, da, &x_t.device()).unsqueeze_dim::<3>(1).repeat_dim(1, h);
        let fused = self.action_time_mlp_in.forward(Tensor::cat(vec![actions, embedding], 2));
        let fused = self.action_time_mlp_out.forward(activation::silu(fused));
        let mut block_start = vec![true, true];
        block_start.extend(std::iter::repeat_n(false, h - 1));
        (Tensor::cat(vec![state_token, fused], 1), SegmentMask::new(vec![vec![true; h + 1]; b], block_start))
    }

    /// Generation head: the two observed frames' outputs averaged, up-sampled by the
    /// strided transposed convolution, LayerNorm and a linear map to the latent channels.
    fn decode_latents(&self, middle: Tensor<3>, views: usize, gh: usize, gw: usize) -> Tensor<5> {
        let [b, _, dg] = middle.dims();
        let s = self.backbone.scale_factor;
        let mean = middle.reshape([b, views, 2, gh, gw, dg]).mean_dim(2).reshape([b * views * gh * gw, dg]);
        let weight = self.upsample_conv.weight.val().reshape([dg, dg * s * s]);
        let bias = self.upsample_conv.bias.val().reshape([1, 1, 1, dg, 1, 1]);
        let painted = mean.matmul(weight).reshape([b * views, gh, gw, dg, s, s]) + bias;
        let (hh, ww) = (gh * s, gw * s);
        let pixels = painted.permute([0, 1, 4, 2, 5, 3]).reshape([b * views, hh * ww, dg]);
        let latents = self.cosmos_out_proj.forward(self.cosmos_out_layer_norm.forward(pixels));
        let c = self.config.latent_dim;
        latents.reshape([b, views, hh, ww, c]).permute([0, 1, 4, 2, 3])
    }

    /// The joint training forward (upstream `QwenA1.forward`) for given noise and time.
    pub fn training_pass(
        &self,
        obs: &Observation,
        actions: Tensor<3>,
        noise: Tensor<3>,
        time: &[f32],
        ctx: &mut ForwardContext,
    ) -> Result<TrainingPass, InputError> {
        self.check_observation(obs)?;
        let b = obs.lang_tokens.len();
        self.check_chunk("actions", &actions, b)?;
        self.check_chunk("noise", &noise, b)?;
        if time.len() != b || time.iter().any(|t| !t.is_finite()) {
            return Err(shape_error("time", format!("needs {b} finite values, got {}", time.len())));
        }
        if obs.gen_latents.dims()[2] < 3 {
            return Err(shape_error("gen_latents", "training needs the future frame (3 frames)".into()));
        }
        let device = actions.device();
        let t = Tensor::<1>::from_data(TensorData::new(time.to_vec(), [b]), &device).reshape([b, 1, 1]);
        let x_t = noise.clone() * t.clone() + actions.clone() * t.neg().add_scalar(1.0);
        let target = noise - actions;

        let (prefix, prefix_mask, features) = self.embed_prefix(obs);
        let (middle, middle_mask) = self.embed_middle(obs);
        let (suffix, suffix_mask) = self.embed_suffix(obs.state.clone(), x_t, time, ctx);
        let mask = SegmentMask::concat(&[&prefix_mask, &middle_mask, &suffix_mask]);
        let bias = attention_bias(&[], &mask, &device);
        let tokens: Vec<Vec<i64>> = obs
            .lang_tokens
            .iter()
            .map(|row| {
                let mut row = row.clone();
                row.resize(mask.len(), PLACEHOLDER_TOKEN);
                row
            })
            .collect();
        let positions = self.positions(&tokens, &mask.pad, &obs.image_grids)?;
        let (cos, sin) = self.rotary(&positions, &device);

        let embeds = [prefix.clone(), middle.clone(), suffix.clone()];
        let mut segments = vec![(PathKind::Und, prefix), (PathKind::Gen, middle), (PathKind::Act, suffix)];
        let mut layers = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            segments = layer.forward(segments, None, bias.clone(), Some((&cos, &sin)), ctx).0;
            layers.push(std::array::from_fn(|i| segments[i].1.clone()));
        }
        let finals = [
            self.und_norm.forward(segments[0].1.clone()),
            self.gen_norm.forward(segments[1].1.clone()),
            self.act_norm.forward(segments[2].1.clone()),
        ];
        let h = self.config.chunk_size;
        let act_len = finals[2].dims()[1];
        let velocity = self.action_out_proj.forward(finals[2].clone().narrow(1, act_len - h, h));
        let action_loss = (velocity.clone() - target).square();

        let [_, views, _, _, lh, lw] = obs.gen_latents.dims();
        let s = self.backbone.scale_factor;
        let predicted_latents = self.decode_latents(finals[1].clone(), views, lh / s, lw / s);
        let future =
            obs.gen_latents.clone().narrow(2, 2, 1).reshape([b, views, self.config.latent_dim, lh, lw]);
        let present: Vec<f32> = obs.view_masks.iter().flatten().map(|&m| m as u8 as f32).collect();
        let count = present.iter().sum::<f32>().max(1.0) * (self.config.latent_dim * lh * lw) as f32;
        let weights = Tensor::<1>::from_data(TensorData::new(present, [b * views]), &device)
            .reshape([b, views, 1, 1, 1]);
        let gen_loss = ((predicted_latents.clone() - future).square() * weights).sum().div_scalar(count);

        Ok(TrainingPass {
            vision_tokens: features.tokens,
            deepstack: features.deepstack,
            positions,
            embeds,
            layers,
            finals,
            velocity,
            action_loss,
            predicted_latents,
            gen_loss,
        })
    }

    /// Qwen3-VL's positions of `tokens` (masked tokens skipped).
    fn positions(
        &self,
        tokens: &[Vec<i64>],
        mask: &[Vec<bool>],
        grids: &[[usize; 3]],
    ) -> Result<MropePositions, InputError> {
        rope_index(tokens, mask, grids, self.backbone.vision.spatial_merge_size, self.special_tokens())
            .map_err(|m| shape_error("lang_tokens", m))
    }

    /// The text paths' rotary tables for `positions`.
    fn rotary(&self, positions: &MropePositions, device: &Device) -> (Tensor<4>, Tensor<4>) {
        positions.tables(self.config.head_dim, self.backbone.rope_theta, self.backbone.mrope_section, device)
    }

    /// One path's tokens through every layer after the cached keys/values `past` (one per
    /// layer); returns the output and each layer's keys/values of `past` plus these tokens.
    fn run_path(
        &self,
        path: PathKind,
        x: Tensor<3>,
        past: Option<&[LayerKv]>,
        bias: Tensor<4>,
        positions: &MropePositions,
        ctx: &mut ForwardContext,
    ) -> (Tensor<3>, Vec<LayerKv>) {
        let (cos, sin) = self.rotary(positions, &x.device());
        let mut x = x;
        let mut kv = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let cache = past.map(|p| &p[l]);
            let (out, layer_kv) =
                layer.forward(vec![(path, x)], cache, bias.clone(), Some((&cos, &sin)), ctx);
            x = out.into_iter().next().expect("one segment").1;
            kv.push(layer_kv);
        }
        (x, kv)
    }

    /// Upstream `sample_actions`: the prefix and the generation tokens are encoded once
    /// and cached; each Euler step runs the action path alone against the cache. Time
    /// starts at 1 and accumulates `dt = −1/steps` in f32 while `t ≥ −dt/2`.
    pub fn sample_actions(
        &self,
        obs: &Observation,
        noise: Tensor<3>,
        steps: usize,
        ctx: &mut ForwardContext,
    ) -> Result<Sampled, InputError> {
        self.check_observation(obs)?;
        let b = obs.lang_tokens.len();
        self.check_chunk("noise", &noise, b)?;
        if steps == 0 {
            return Err(shape_error("steps", "needs at least one Euler step".into()));
        }
        let device = noise.device();
        let (prefix, prefix_mask, _) = self.embed_prefix(obs);
        let positions = self.positions(&obs.lang_tokens, &obs.lang_masks, &obs.image_grids)?;
        let bias = attention_bias(&[], &prefix_mask, &device);
        let (_, kv) = self.run_path(PathKind::Und, prefix, None, bias, &positions, ctx);

        let (middle, middle_mask) = self.embed_middle(obs);
        let middle_positions = MropePositions::following(&positions.max_per_axis(), middle_mask.len());
        let bias = attention_bias(&prefix_mask.pad, &middle_mask, &device);
        let (_, kv) = self.run_path(PathKind::Gen, middle, Some(&kv), bias, &middle_positions, ctx);
        let cached_pad = SegmentMask::concat(&[&prefix_mask, &middle_mask]).pad;
        let after_middle = middle_positions.max_per_axis();

        let h = self.config.chunk_size;
        let dt = -1.0f32 / steps as f32;
        let mut time = 1.0f32;
        let mut x_t = noise;
        let mut velocities = Vec::with_capacity(steps);
        while time >= -dt / 2.0 {
            let (suffix, suffix_mask) =
                self.embed_suffix(obs.state.clone(), x_t.clone(), &vec![time; b], ctx);
            let suffix_positions = MropePositions::following(&after_middle, suffix_mask.len());
            let bias = attention_bias(&cached_pad, &suffix_mask, &device);
            let (y, _) = self.run_path(PathKind::Act, suffix, Some(&kv), bias, &suffix_positions, ctx);
            let y = self.act_norm.forward(y);
            let len = y.dims()[1];
            let v = self.action_out_proj.forward(y.narrow(1, len - h, h));
            x_t = x_t + v.clone().mul_scalar(dt);
            velocities.push(v);
            time += dt;
        }
        Ok(Sampled { actions: x_t, velocities })
    }
}
