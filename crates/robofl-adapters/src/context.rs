//! Per-forward state that modules share: the dropout RNG, whether dropout is active, and
//! the router probabilities recorded for pooling.

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::module_path::{ModulePath, PathKind};

/// A probe's intervention on the routing of one path (paper, "Routing Coupling and
/// Intervention"): the router still computes and records its own dense distribution `p`;
/// the experts are then mixed with the intervened weights instead of `p`'s top-k.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RouteIntervention {
    /// Every expert of the bank mixed with weight 1/E (the flat distribution, whose top-k
    /// would be a tie, keeps all E).
    Uniform,
    /// Each token's `p` with its expert entries permuted at random (ForwardContext's
    /// RNG), then top-k renormalised as usual.
    Scrambled,
    /// Every token sent to this one expert slot with weight 1 (the oracle and
    /// wrong-expert controls of the routing diagnostics).
    Expert(usize),
}

/// Which expert banks a probe's intervention applies to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InterventionScope {
    /// Every bank of every path.
    Every,
    /// Every bank of one path.
    Path(PathKind),
    /// One bank alone (what one router's choice is worth, the others routing as usual).
    Bank(ModulePath),
}

impl InterventionScope {
    pub fn covers(self, module: ModulePath) -> bool {
        match self {
            InterventionScope::Every => true,
            InterventionScope::Path(path) => path == module.path(),
            InterventionScope::Bank(bank) => bank == module,
        }
    }
}

/// How a training forward mixes each expert bank's experts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExpertMixing {
    /// With π, the router's renormalised top-k weights (the paper).
    #[default]
    Routed,
    /// Router exploration (a study knob outside the paper): every token is served by one
    /// expert drawn from its router's dense `p` (Gumbel-max, so `e ~ Categorical(p)`),
    /// and the router learns through the straight-through gradient of the Gumbel-softmax
    /// sample at `temperature` ([`crate::router::sampled_top1`]). Each expert is then
    /// judged on the tokens it serves alone, not through a blend, and a slot that holds
    /// little probability still serves some tokens.
    SampledTop1 { temperature: f32 },
}

/// Dense (pre-top-k) router probabilities of one expert bank in one forward.
#[derive(Clone, Debug)]
pub struct RouteRecord {
    /// The expert bank's projection.
    pub module: ModulePath,
    /// `(batch, tokens, experts)`.
    pub probs: Tensor<3>,
    /// 1 where the token used the expert (after top-k, and the expert gate if any), same
    /// shape, no gradient.
    pub active: Tensor<3>,
    /// The mixing weights π the experts were combined with (a probe's intervention
    /// included), same shape.
    pub weights: Tensor<3>,
}

pub struct ForwardContext {
    rng: ChaCha8Rng,
    /// Dropout is applied only when set (training).
    pub training: bool,
    /// Router probabilities of every expert bank the forward went through, in order.
    pub routes: Vec<RouteRecord>,
    /// How many prefix (U | G | state) and suffix (action) passes ran: lets tests prove the
    /// prefix is computed once per inference call.
    pub prefix_passes: usize,
    pub suffix_passes: usize,
    /// Probes only: the intervention and the expert banks it applies to.
    pub intervention: Option<(InterventionScope, RouteIntervention)>,
    /// Each sample's task evidence `(B, d_context)` for the routers that read it (set by
    /// the model before its expert banks run; `None`: the routers read their tokens only).
    pub route_evidence: Option<Tensor<2>>,
    /// How the experts are mixed in training (outside training, and under a probe's
    /// intervention, the routers' π or the intervention mix them).
    pub mixing: ExpertMixing,
}

impl ForwardContext {
    pub fn train(seed: u64) -> Self {
        Self::new(seed, true)
    }

    /// Shard `shard` of a data-parallel training step whose seed is `seed`: its own ChaCha
    /// stream of that seed, so that shards draw independent dropout masks (shard 0 draws
    /// what [`ForwardContext::train`] would).
    pub fn train_shard(seed: u64, shard: u64) -> Self {
        let mut ctx = Self::new(seed, true);
        ctx.rng.set_stream(shard);
        ctx
    }

    pub fn eval() -> Self {
        Self::new(0, false)
    }

    fn new(seed: u64, training: bool) -> Self {
        ForwardContext {
            rng: ChaCha8Rng::seed_from_u64(seed),
            training,
            routes: Vec::new(),
            prefix_passes: 0,
            suffix_passes: 0,
            intervention: None,
            route_evidence: None,
            mixing: ExpertMixing::Routed,
        }
    }

    /// Inverted dropout with keep-probability `1 − p`, as `torch.nn.Dropout`; identity
    /// outside training or for `p = 0`.
    pub fn dropout<const D: usize>(&mut self, x: Tensor<D>, p: f32) -> Tensor<D> {
        if !self.training || p <= 0.0 {
            return x;
        }
        let shape = x.shape();
        let n = shape.num_elements();
        let keep = 1.0 - p;
        let scale = 1.0 / keep;
        let mask: Vec<f32> = (0..n).map(|_| if self.rng.gen::<f32>() < keep { scale } else { 0.0 }).collect();
        let device: Device = x.device();
        x * Tensor::<D>::from_data(TensorData::new(mask, shape), &device)
    }

    /// The intervention that applies to an expert bank of `module`, if any.
    pub fn intervention_for(&self, module: ModulePath) -> Option<RouteIntervention> {
        self.intervention.filter(|(scope, _)| scope.covers(module)).map(|(_, i)| i)
    }

    /// A uniform `[0, 1)` value from the forward's RNG (scrambling draws its permutations
    /// from it).
    pub fn uniform_draw(&mut self) -> f32 {
        self.rng.gen::<f32>()
    }

    /// The temperature of [`ExpertMixing::SampledTop1`] when this forward trains with it.
    pub fn sampling_temperature(&self) -> Option<f32> {
        match self.mixing {
            ExpertMixing::SampledTop1 { temperature } if self.training => Some(temperature),
            _ => None,
        }
    }

    /// Standard Gumbel noise `−ln(−ln u)`, `u ~ U(0, 1)` open, from the forward's RNG.
    pub fn gumbel_noise(&mut self, shape: [usize; 2], device: &Device) -> Tensor<2> {
        let n = shape[0] * shape[1];
        let noise: Vec<f32> =
            (0..n).map(|_| -(-self.rng.gen_range(f32::MIN_POSITIVE..1.0f32).ln()).ln()).collect();
        Tensor::from_data(TensorData::new(noise, shape), device)
    }

    pub fn record_route(
        &mut self,
        module: ModulePath,
        probs: Tensor<3>,
        active: Tensor<3>,
        weights: Tensor<3>,
    ) {
        self.routes.push(RouteRecord { module, probs, active, weights });
    }
}
