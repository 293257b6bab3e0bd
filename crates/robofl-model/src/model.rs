//! The world-action model: embeddings of the three paths, the MoT layers, the future-latent
//! generation head and the flow-matching action head.

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use robofl_adapters::{init, AdaptedLinear, AdapterKind, Dense, ForwardContext, ModulePath, PathKind};

use crate::activation;
use crate::batch::{ObservationBatch, TrainingBatch};
use crate::config::{ModelConfig, ACTION_HEAD};
use crate::flow_matching;
use crate::mot::{attention_bias, Block, LayerKv, MotLayer};
use crate::norm::RmsNorm;

/// λ_gen, the generation-loss weight (paper, "MoSAIC Configuration").
pub const LAMBDA_GEN: f32 = 0.01;

#[derive(Module, Debug)]
pub struct WorldActionModel {
    /// U: instruction token embedding `(vocab, d_u)`.
    pub und_token_embed: Param<Tensor<2>>,
    /// U: image patch embedding `3·p² → d_u`.
    pub und_patch_proj: Dense,
    /// U: learned positions of instruction and patch tokens `(T_u, d_u)`.
    pub und_pos_embed: Param<Tensor<2>>,
    /// G: frozen-tokenizer latent embedding `latent_dim → d_g`.
    pub gen_latent_proj: Dense,
    /// G: learned positions of (frame, view, cell) latents `(T_g, d_g)`.
    pub gen_pos_embed: Param<Tensor<2>>,
    /// A: the projected state token (adaptable).
    pub state_proj: AdaptedLinear,
    /// Shared action head: noisy actions in, fused with the flow time, velocity out.
    pub action_in_proj: Dense,
    pub action_time_mlp_in: Dense,
    pub action_time_mlp_out: Dense,
    pub action_out_proj: Dense,
    pub layers: Vec<MotLayer>,
    pub gen_norm: RmsNorm,
    pub act_norm: RmsNorm,
    /// G: predicts the future frame's latents from the current frame's tokens.
    pub gen_head: Dense,
    #[module(skip)]
    pub config: ModelConfig,
}

/// What one joint forward predicts.
pub struct Predictions {
    /// `v_θ(x_t, t, c)`, `(B, H, A)`.
    pub velocity: Tensor<3>,
    /// Predicted future latents, `(B, V·g², latent_dim)`.
    pub future_latents: Tensor<3>,
}

/// The terms of the training objective `L_action + λ_gen L_gen` (each a scalar tensor).
pub struct Losses {
    pub total: Tensor<1>,
    pub action: Tensor<1>,
    pub gen: Tensor<1>,
}

/// The random draws of one flow-matching training step: `t` per sample and the noise ε,
/// `(B, H, A)` values in row-major order, drawn in that order from the step's RNG.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowDraws {
    pub t: Vec<f32>,
    pub noise: Vec<f32>,
}

impl FlowDraws {
    /// `samples` flow times, then `samples · per_sample` noise values.
    pub fn draw(samples: usize, per_sample: usize, rng: &mut impl Rng) -> Self {
        let t = flow_matching::sample_time(samples, rng);
        FlowDraws { t, noise: flow_matching::sample_noise_values(samples * per_sample, rng) }
    }

    /// The draws of samples `range` (a shard of the batch).
    pub fn rows(&self, range: std::ops::Range<usize>) -> Self {
        let per_sample = self.noise.len() / self.t.len().max(1);
        FlowDraws {
            t: self.t[range.clone()].to_vec(),
            noise: self.noise[range.start * per_sample..range.end * per_sample].to_vec(),
        }
    }
}

/// Which parameters a training run updates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrainScope {
    /// Every base weight (pretraining).
    Full,
    /// Adapters (LoRA factors, experts, routers) and the shared action head; the base is
    /// frozen.
    AdaptersAndHead,
}

impl TrainScope {
    pub fn trains(self, path: &str) -> bool {
        match self {
            TrainScope::Full => true,
            TrainScope::AdaptersAndHead => is_adapter_path(path) || is_action_head_path(path),
        }
    }

    /// `module` with gradients required exactly on the parameters this scope trains.
    pub fn apply<M: Module>(self, module: M) -> M {
        struct Scoper {
            path: Vec<String>,
            scope: TrainScope,
        }
        impl ModuleMapper for Scoper {
            fn enter_module(&mut self, name: &str, _: &str) {
                self.path.push(name.to_string());
            }
            fn exit_module(&mut self, _: &str, _: &str) {
                self.path.pop();
            }
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let trains = self.scope.trains(&self.path.join("."));
                param.set_require_grad(trains)
            }
        }
        module.map(&mut Scoper { path: Vec::new(), scope: self })
    }
}

/// LoRA factors, expert factors, routers and gates of an adapted module.
pub fn is_adapter_path(path: &str) -> bool {
    ModulePath::is_adapter_key(path)
}

pub fn is_action_head_path(path: &str) -> bool {
    ACTION_HEAD.iter().any(|p| path.starts_with(&format!("{p}.")))
}

fn param(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(init::tensor(values, shape, device))
}

impl WorldActionModel {
    /// A freshly initialised model; `adapters` is attached to every adapted module.
    pub fn new(config: &ModelConfig, adapters: &AdapterKind, seed: u64, device: &Device) -> Self {
        let c = config;
        let s = |p: &str| init::derive_seed(seed, p);
        let (du, dg, da) = (c.und.hidden, c.gen.hidden, c.act.hidden);
        let patch = 3 * c.patch_size * c.patch_size;
        let dense = |p: &str, i, o| Dense::new(i, o, true, s(p), device);
        WorldActionModel {
            und_token_embed: param(
                init::uniform(c.vocab_size * du, 0.1, s("und_token_embed")),
                [c.vocab_size, du],
                device,
            ),
            und_patch_proj: dense("und_patch_proj", patch, du),
            und_pos_embed: param(
                init::uniform(c.und_tokens() * du, 0.1, s("und_pos_embed")),
                [c.und_tokens(), du],
                device,
            ),
            gen_latent_proj: dense("gen_latent_proj", c.latent_dim, dg),
            gen_pos_embed: param(
                init::uniform(c.gen_tokens() * dg, 0.1, s("gen_pos_embed")),
                [c.gen_tokens(), dg],
                device,
            ),
            state_proj: AdaptedLinear::new(
                ModulePath::StateProj,
                c.state_dim,
                da,
                true,
                adapters,
                seed,
                device,
            ),
            action_in_proj: dense("action_in_proj", c.action_dim, da),
            action_time_mlp_in: dense("action_time_mlp_in", 2 * da, da),
            action_time_mlp_out: dense("action_time_mlp_out", da, da),
            action_out_proj: dense("action_out_proj", da, c.action_dim),
            layers: (0..c.num_layers).map(|l| MotLayer::new(c, l, adapters, seed, device)).collect(),
            gen_norm: RmsNorm::new(dg, c.rms_eps, device),
            act_norm: RmsNorm::new(da, c.rms_eps, device),
            gen_head: dense("gen_head", dg, c.latent_dim),
            config: c.clone(),
        }
    }

    /// Every adapted projection, in the order of [`ModelConfig::adapted_modules`]: layer,
    /// then path, then projection, then the state projection.
    pub fn adapted_linears(&self) -> Vec<&AdaptedLinear> {
        let blocks = self.layers.iter().flat_map(|l| l.blocks());
        blocks.flat_map(|b| b.projections()).chain([&self.state_proj]).collect()
    }

    pub fn adapted_linears_mut(&mut self) -> Vec<&mut AdaptedLinear> {
        let blocks = self.layers.iter_mut().flat_map(|l| l.blocks_mut());
        blocks.flat_map(|b| b.projections_mut()).chain([&mut self.state_proj]).collect()
    }

    /// Replace the adapters of every adapted module by fresh ones of `kind`.
    pub fn with_adapters(mut self, kind: &AdapterKind, seed: u64) -> Self {
        let device = self.und_token_embed.val().device();
        for lin in self.adapted_linears_mut() {
            lin.attach(kind, seed, &device);
        }
        self
    }

    /// Whether any router reads its sample's task evidence (`routing.router_input =
    /// "token-and-task"`); the paper's routers do not, and no evidence is computed for them.
    fn reads_task_evidence(&self) -> bool {
        self.adapted_linears().iter().any(|l| l.experts.as_ref().is_some_and(|b| b.router.context.is_some()))
    }

    /// Set which parameters require gradients: those whose module path `scope` trains.
    pub fn with_scope(self, scope: TrainScope) -> Self {
        scope.apply(self)
    }

    /// Token segments, blocks and key validity of the prefix `U | G | state`.
    fn embed_prefix(&self, obs: &ObservationBatch, ctx: &mut ForwardContext) -> Tokens {
        let c = &self.config;
        let b = obs.batch;
        let l = c.max_instruction_tokens;
        // 1. U: instruction embeddings and patch embeddings, plus positions: (B, T_u, d_u)
        let ids = obs.token_ids.clone().reshape([b * l]);
        let words = self.und_token_embed.val().select(0, ids).reshape([b, l, c.und.hidden]);
        let patches = self.und_patch_proj.forward(obs.patches.clone());
        let und = Tensor::cat(vec![words, patches], 1) + self.und_pos_embed.val().unsqueeze::<3>();
        ctx.route_evidence = self.reads_task_evidence().then(|| task_evidence(&und, &obs.und_valid));
        // 2. G: frozen-tokenizer latents of past and current frames: (B, T_g, d_g)
        let gen =
            self.gen_latent_proj.forward(obs.gen_latents.clone()) + self.gen_pos_embed.val().unsqueeze::<3>();
        // 3. A: the state token: (B, 1, d_a)
        let state = self.state_proj.forward(obs.state.clone().unsqueeze_dim::<3>(1), ctx);

        let mut blocks = vec![Block::Und; c.und_tokens()];
        blocks.extend(std::iter::repeat_n(Block::Gen, c.gen_tokens()));
        blocks.push(Block::State);
        let valid = (0..b)
            .map(|i| {
                let mut v = obs.und_valid[i].clone();
                v.extend_from_slice(&obs.gen_valid[i]);
                v.push(true);
                v
            })
            .collect();
        Tokens {
            segments: vec![(PathKind::Und, und), (PathKind::Gen, gen), (PathKind::Act, state)],
            blocks,
            valid,
        }
    }

    /// Noisy action tokens fused with the flow time through the action-time MLP:
    /// `mlp_out(swish(mlp_in([action_in(x_t), φ(t)])))`, `(B, H, d_a)`.
    fn embed_actions(&self, x_t: Tensor<3>, t: &[f32]) -> Tensor<3> {
        let h = x_t.dims()[1];
        let da = self.config.act.hidden;
        let device = x_t.device();
        let actions = self.action_in_proj.forward(x_t);
        let time = flow_matching::time_embedding(t, da, &device).unsqueeze_dim::<3>(1).repeat_dim(1, h);
        let fused = self.action_time_mlp_in.forward(Tensor::cat(vec![actions, time], 2));
        self.action_time_mlp_out.forward(activation::silu(fused))
    }

    fn velocity_head(&self, action_tokens: Tensor<3>) -> Tensor<3> {
        self.action_out_proj.forward(self.act_norm.forward(action_tokens))
    }

    /// One joint forward over `U | G | state | actions` (training).
    pub fn forward(
        &self,
        obs: &ObservationBatch,
        x_t: Tensor<3>,
        t: &[f32],
        ctx: &mut ForwardContext,
    ) -> Predictions {
        let c = &self.config;
        let h = c.chunk_size;
        let Tokens { mut segments, mut blocks, mut valid } = self.embed_prefix(obs, ctx);
        // The action path runs as one segment: the state token, then the H action tokens.
        let (path, state) = segments.pop().expect("prefix ends with the state token");
        segments.push((path, Tensor::cat(vec![state, self.embed_actions(x_t, t)], 1)));
        blocks.extend(std::iter::repeat_n(Block::Actions, h));
        for v in valid.iter_mut() {
            v.extend(std::iter::repeat_n(true, h));
        }
        let device = obs.state.device();
        let bias = attention_bias(&blocks, &blocks, &valid, &device);
        for layer in &self.layers {
            segments = layer.forward(segments, None, bias.clone(), None, ctx).0;
        }
        // Segments: U, G, A (state, actions).
        let gen = segments[1].1.clone();
        let current =
            gen.narrow(1, c.num_views() * c.latents_per_view(), c.num_views() * c.latents_per_view());
        Predictions {
            velocity: self.velocity_head(segments[2].1.clone().narrow(1, 1, h)),
            future_latents: self.gen_head.forward(self.gen_norm.forward(current)),
        }
    }

    /// `L_action + λ_gen L_gen` on one batch; noise and flow times from `rng`.
    pub fn loss(&self, batch: &TrainingBatch, rng: &mut impl Rng, ctx: &mut ForwardContext) -> Losses {
        let [b, h, a] = batch.actions.dims();
        let draws = FlowDraws::draw(b, h * a, rng);
        self.loss_on(batch, &draws, None, ctx)
    }

    /// The objective on `batch` under given flow draws. With `whole`, the valid-entry
    /// counts `(actions, future latents)` of the batch that `batch` is a shard of, the
    /// losses are that shard's share: the shards' losses add up to the whole batch's.
    pub fn loss_on(
        &self,
        batch: &TrainingBatch,
        draws: &FlowDraws,
        whole: Option<(usize, usize)>,
        ctx: &mut ForwardContext,
    ) -> Losses {
        let (x_t, u_t) = flow_inputs(batch, draws);
        let pred = self.forward(&batch.obs, x_t, &draws.t, ctx);
        let mask = batch.action_mask.clone();
        let (future, future_mask) = (batch.future_latents.clone(), batch.future_mask.clone());
        let (action, gen) = match whole {
            None => (
                flow_matching::masked_mse(pred.velocity, u_t, mask),
                flow_matching::masked_mse(pred.future_latents, future, future_mask),
            ),
            Some((actions, latents)) => (
                flow_matching::masked_mse_share(pred.velocity, u_t, mask, actions),
                flow_matching::masked_mse_share(pred.future_latents, future, future_mask, latents),
            ),
        };
        Losses { total: action.clone() + gen.clone().mul_scalar(LAMBDA_GEN), action, gen }
    }

    /// Each sample's action loss (`MSE_valid` over its own valid entries) under given flow
    /// draws: what a choice between forwards made per sample compares (router assignment).
    pub fn sample_action_losses(
        &self,
        batch: &TrainingBatch,
        draws: &FlowDraws,
        ctx: &mut ForwardContext,
    ) -> Vec<f32> {
        let (x_t, u_t) = flow_inputs(batch, draws);
        let pred = self.forward(&batch.obs, x_t, &draws.t, ctx);
        let losses = flow_matching::masked_mse_per_sample(pred.velocity, u_t, batch.action_mask.clone());
        losses.into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default()
    }

    /// Keys/values of the prefix `U | G | state` for every layer, computed once.
    pub fn encode_prefix(&self, obs: &ObservationBatch, ctx: &mut ForwardContext) -> Prefix {
        ctx.prefix_passes += 1;
        let Tokens { mut segments, blocks, valid } = self.embed_prefix(obs, ctx);
        let device = obs.state.device();
        let bias = attention_bias(&blocks, &blocks, &valid, &device);
        let mut kv = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (next, layer_kv) = layer.forward(segments, None, bias.clone(), None, ctx);
            segments = next;
            kv.push(layer_kv);
        }
        let evidence = ctx.route_evidence.clone();
        Prefix { kv, blocks, valid, evidence }
    }

    /// `v_θ(x_t, t, c)` for the action tokens alone, attending to a cached prefix.
    pub fn velocity_with_prefix(
        &self,
        prefix: &Prefix,
        x_t: Tensor<3>,
        t: &[f32],
        ctx: &mut ForwardContext,
    ) -> Tensor<3> {
        ctx.suffix_passes += 1;
        ctx.route_evidence = prefix.evidence.clone();
        let h = x_t.dims()[1];
        let device = x_t.device();
        let mut keys = prefix.blocks.clone();
        keys.extend(std::iter::repeat_n(Block::Actions, h));
        let valid: Vec<Vec<bool>> = prefix
            .valid
            .iter()
            .map(|v| {
                let mut v = v.clone();
                v.extend(std::iter::repeat_n(true, h));
                v
            })
            .collect();
        let bias = attention_bias(&vec![Block::Actions; h], &keys, &valid, &device);
        let mut segments = vec![(PathKind::Act, self.embed_actions(x_t, t))];
        for (layer, kv) in self.layers.iter().zip(&prefix.kv) {
            segments = layer.forward(segments, Some(kv), bias.clone(), None, ctx).0;
        }
        self.velocity_head(segments.remove(0).1)
    }

    /// Sample an action chunk: the prefix is encoded once, then `inference_steps` Euler
    /// steps each run only the action tokens. `x1` is the initial noise `(B, H, A)`.
    pub fn sample_actions(
        &self,
        obs: &ObservationBatch,
        x1: Tensor<3>,
        ctx: &mut ForwardContext,
    ) -> Tensor<3> {
        let prefix = self.encode_prefix(obs, ctx);
        let b = obs.batch;
        flow_matching::euler_integrate(x1, self.config.inference_steps, |x, t| {
            self.velocity_with_prefix(&prefix, x, &vec![t; b], ctx)
        })
    }
}

/// Token segments in mask order, each token's attention block, and per-sample validity.
struct Tokens {
    segments: Vec<(PathKind, Tensor<3>)>,
    blocks: Vec<Block>,
    valid: Vec<Vec<bool>>,
}

/// `x_t` and the target velocity `u_t` of `batch` under `draws`.
fn flow_inputs(batch: &TrainingBatch, draws: &FlowDraws) -> (Tensor<3>, Tensor<3>) {
    let dims = batch.actions.dims();
    let device = batch.actions.device();
    let noise = Tensor::<3>::from_data(TensorData::new(draws.noise.clone(), dims), &device);
    let t_tensor = Tensor::<1>::from_floats(draws.t.as_slice(), &device);
    let x_t = flow_matching::interpolate(batch.actions.clone(), noise.clone(), t_tensor);
    (x_t, flow_matching::target_velocity(batch.actions.clone(), noise))
}

/// Cached prefix of one inference call.
pub struct Prefix {
    pub kv: Vec<LayerKv>,
    pub blocks: Vec<Block>,
    pub valid: Vec<Vec<bool>>,
    /// The samples' task evidence, for routers that read it.
    pub evidence: Option<Tensor<2>>,
}

/// Each sample's task evidence for the routers that read it (`routing.router_input =
/// "token-and-task"`): the mean of its valid understanding-path input tokens (instruction
/// words and observation patches), `(B, d_u)`, detached — evidence, not a path for
/// gradients into the embeddings. An all-invalid sample gets zero evidence.
pub fn task_evidence(und: &Tensor<3>, und_valid: &[Vec<bool>]) -> Tensor<2> {
    let [b, t, d] = und.dims();
    let mut weights = Vec::with_capacity(b * t);
    for valid in und_valid.iter().take(b) {
        let n = valid.iter().take(t).filter(|v| **v).count();
        let w = if n == 0 { 0.0 } else { 1.0 / n as f32 };
        weights.extend((0..t).map(|i| if valid.get(i).copied().unwrap_or(false) { w } else { 0.0 }));
    }
    weights.resize(b * t, 0.0);
    let weights = Tensor::<3>::from_data(TensorData::new(weights, [b, t, 1]), &und.device());
    (und.clone().detach() * weights).sum_dim(1).reshape([b, d])
}
