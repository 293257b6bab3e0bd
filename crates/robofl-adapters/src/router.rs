//! The selection router of one adapted projection (paper, "Routed Expert Integration"):
//! dense probabilities `p = softmax(W_r z)` over the E experts — the pre-top-k
//! distribution pooled into `q^P` — and the renormalised top-k weights
//! `π_e = p_e 1[e ∈ topk(p)] / Σ_{j ∈ topk(p)} p_j` that mix the experts.
//!
//! With `context > 0` (a study knob outside the paper, `routing.router_input =
//! "token-and-task"`) the logits also read the token's sample-level task evidence `c`
//! (the pooled understanding-path embedding of its observation and instruction):
//! `p = softmax(W_r z + W_c c)`, `W_c` starting at zero so that the router starts as the
//! paper's.
//!
//! [`Gating::Dual`] adds the expert side of the FedVLA-style baseline's dual gate (see
//! [`dual_gated`]): the tokens still pick their top-k candidates, and each candidate
//! expert then decides whether to take the token.

use burn::module::{Module, Param};
use burn::tensor::{activation, Device, IndexingUpdateOp, Int, Tensor};
use serde::{Deserialize, Serialize};

use crate::init;

/// How a router turns probabilities into the experts a token uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Gating {
    /// Token-side top-k (MoSAIC's server, FedMoE).
    #[default]
    TopK,
    /// Token-side top-k candidates, each kept only if its expert's learned threshold
    /// admits the token (FedVLA-style dual gating).
    Dual,
}

impl Gating {
    pub fn is_top_k(&self) -> bool {
        *self == Gating::TopK
    }
}

/// What a selection router reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RouterInput {
    /// The token alone: the paper's `π_m(z)`.
    #[default]
    Token,
    /// The token and its sample's task evidence (a study knob outside the paper).
    TokenAndTask,
}

/// What one bank's router is: E experts, k_route, and its gating.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RoutingConfig {
    pub experts: usize,
    pub top_k: usize,
    pub gating: Gating,
    /// Width of the task evidence the router also reads; 0: the token alone (the paper).
    pub context: usize,
}

#[derive(Module, Debug)]
pub struct Router {
    /// `(E, d_in)`, no bias.
    pub weight: Param<Tensor<2>>,
    /// Dual gating only: per-expert threshold logits `g`, `(E,)`; expert e admits a
    /// candidate token when `p_e ≥ σ(g_e)`.
    pub expert_gate: Option<Param<Tensor<1>>>,
    /// `W_c`, `(E, d_context)`: the weight on the sample's task evidence, when the router
    /// reads it.
    pub context: Option<Param<Tensor<2>>>,
    #[module(skip)]
    pub top_k: usize,
}

pub struct RouterOutput {
    /// Dense pre-top-k probabilities, `(N, E)`.
    pub probs: Tensor<2>,
    /// Mixing weights π, `(N, E)`, zero outside the experts the token uses.
    pub weights: Tensor<2>,
    /// 1 where the token uses the expert, else 0, `(N, E)`; carries no gradient.
    pub active: Tensor<2>,
}

impl Router {
    pub fn new(d_in: usize, routing: RoutingConfig, seed: u64, device: &Device) -> Self {
        let RoutingConfig { experts, top_k, gating, context } = routing;
        assert!(top_k >= 1 && top_k <= experts, "top-k must be in 1..=E");
        let w = init::uniform(experts * d_in, init::kaiming_uniform_bound(d_in), seed);
        let expert_gate = match gating {
            Gating::TopK => None,
            Gating::Dual => {
                let g = vec![initial_gate_logit(experts); experts];
                Some(Param::from_tensor(init::tensor(g, [experts], device)))
            }
        };
        let context = (context > 0).then(|| Param::from_tensor(Tensor::zeros([experts, context], device)));
        Router {
            weight: Param::from_tensor(init::tensor(w, [experts, d_in], device)),
            expert_gate,
            context,
            top_k,
        }
    }

    /// Width of the task evidence this router reads (0: none).
    pub fn context_width(&self) -> usize {
        self.context.as_ref().map_or(0, |c| c.val().dims()[1])
    }

    pub fn experts(&self) -> usize {
        self.weight.val().dims()[0]
    }

    /// Route rows `z: (N, d_in)`; `evidence: (N, d_context)` is each row's task evidence,
    /// read only by a router that has a context weight (a forward without evidence routes
    /// on the token alone).
    pub fn forward(&self, z: Tensor<2>, evidence: Option<Tensor<2>>) -> RouterOutput {
        let mut logits = z.matmul(self.weight.val().transpose());
        if let (Some(w_c), Some(c)) = (&self.context, evidence) {
            logits = logits + c.matmul(w_c.val().transpose());
        }
        let probs = activation::softmax(logits, 1);
        let (weights, active) = match &self.expert_gate {
            None => top_k_gated(probs.clone(), self.top_k),
            Some(gate) => dual_gated(probs.clone(), gate.val(), self.top_k),
        };
        RouterOutput { probs, weights, active }
    }
}

/// Thresholds start at the uniform probability `1/E`: an expert first admits the
/// candidates that give it more than an even share (at most 1/2, so that a one-expert
/// bank gets a finite logit).
pub fn initial_gate_logit(experts: usize) -> f32 {
    let tau = (1.0 / experts.max(1) as f64).min(0.5);
    (tau / (1.0 - tau)).ln() as f32
}

/// Indices of the k largest entries of every row, largest first; a constant of the forward.
fn top_indices(probs: &Tensor<2>, k: usize) -> Tensor<2, Int> {
    probs.clone().detach().topk_with_indices(k, 1).1
}

/// 1 at `idx` in every row of an `(N, E)` mask, 0 elsewhere.
fn mask_at(idx: Tensor<2, Int>, [n, e]: [usize; 2], device: &Device) -> Tensor<2> {
    let k = idx.dims()[1];
    Tensor::<2>::zeros([n, e], device).scatter(1, idx, Tensor::ones([n, k], device), IndexingUpdateOp::Assign)
}

fn renormalized(kept: Tensor<2>) -> Tensor<2> {
    let total = kept.clone().sum_dim(1);
    kept / total
}

/// `(π, mask)` from dense probabilities: keep the k largest per row, renormalise them to
/// sum to 1. The selection is a constant of the forward; gradients flow through the kept
/// values. With `k ≥ E` every expert is kept and π is p itself.
pub fn top_k_gated(probs: Tensor<2>, k: usize) -> (Tensor<2>, Tensor<2>) {
    let dims = probs.dims();
    let device = probs.device();
    if k >= dims[1] {
        return (probs, Tensor::ones(dims, &device));
    }
    let mask = mask_at(top_indices(&probs, k), dims, &device);
    (renormalized(probs * mask.clone()), mask)
}

/// `(weights, one-hot)` of [`crate::ExpertMixing::SampledTop1`] from dense `probs: (N, E)`
/// and standard Gumbel noise `g` of the same shape: the soft sample
/// `y = softmax((ln p + g) / T)`, the hard sample `h = onehot(argmax y)` (at any `T`,
/// `argmax(ln p + g) ~ Categorical(p)`), and `weights = h + (y − stop_gradient(y))`:
/// the forward mixes with `h` alone, the backward differentiates `y` (Jang, Gu & Poole,
/// 2017, straight-through Gumbel-softmax).
pub fn sampled_top1(probs: Tensor<2>, gumbel: Tensor<2>, temperature: f32) -> (Tensor<2>, Tensor<2>) {
    let dims = probs.dims();
    let perturbed = probs.clamp_min(f32::MIN_POSITIVE).log() + gumbel;
    let soft = activation::softmax(perturbed.div_scalar(temperature), 1);
    let hard = mask_at(top_indices(&soft, 1), dims, &soft.device());
    (hard.clone() + (soft.clone() - soft.detach()), hard)
}

/// π alone of [`top_k_gated`].
pub fn top_k_renormalized(probs: Tensor<2>, k: usize) -> Tensor<2> {
    top_k_gated(probs, k).0
}

/// The FedVLA-style dual gate, our reading of DGMoE (Miao et al., 2025: "not only input
/// tokens but also self-aware experts adaptively decide their activation"), whose exact
/// rule is not available here. Token side: the candidates `C = topk(p)`. Expert side:
/// candidate e is admitted when `p_e ≥ τ_e`, `τ_e = σ(g_e)` learned per expert; the
/// token's best expert is always admitted, so no token loses its adapter. Then
/// `π_e = p_e m_e / Σ_j p_j m_j`.
///
/// The admission `m_e = 1[e ∈ C](1[p_e ≥ τ_e] ∨ 1[e = argmax p])` has no gradient, so
/// the thresholds learn through a straight-through surrogate: the forward uses `m`, the
/// backward the gradient of `1[e ∈ C] σ((p_e − τ_e)/T)`, `T = 1/E`.
/// Returns `(π, m)`.
pub fn dual_gated(probs: Tensor<2>, gate_logits: Tensor<1>, k: usize) -> (Tensor<2>, Tensor<2>) {
    let [n, e] = probs.dims();
    let device = probs.device();
    // One selection serves both masks: the candidates, and the best of them (column 0).
    let idx = top_indices(&probs, k.min(e));
    let best = mask_at(idx.clone().narrow(1, 0, 1), [n, e], &device);
    let candidates = mask_at(idx, [n, e], &device);
    let tau = activation::sigmoid(gate_logits).unsqueeze_dim::<2>(0).expand([n, e]);
    let margin = probs.clone() - tau;
    let admitted = margin.clone().detach().greater_equal_elem(0.0).float();
    let hard = (candidates.clone() * admitted).max_pair(best);
    let soft = activation::sigmoid(margin.mul_scalar(e as f32)) * candidates;
    let mask = hard.clone() + (soft.clone() - soft.detach());
    (renormalized(probs * mask), hard)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    fn tensor2(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    #[test]
    fn task_evidence_adds_its_own_logits() {
        let d = Device::flex();
        let routing = RoutingConfig { experts: 2, top_k: 2, gating: Gating::TopK, context: 1 };
        let mut router = Router::new(2, routing, 0, &d);
        router.weight = Param::from_tensor(tensor2(vec![1.0, 0.0, 0.0, 1.0], [2, 2], &d));
        router.context = Some(Param::from_tensor(tensor2(vec![0.5, -0.5], [2, 1], &d)));
        let z = tensor2(vec![1.0, 1.0], [1, 2], &d);
        let c = tensor2(vec![2.0], [1, 1], &d);
        // logits (1, 1) + (1, -1) = (2, 0): p_0 = 1 / (1 + e^-2) = 0.880797
        let p: Vec<f32> = router.forward(z.clone(), Some(c)).probs.into_data().try_to_vec::<f32>().unwrap();
        assert!((p[0] - 0.880_797).abs() < 1e-5, "{p:?}");
        // without evidence the same router reads the token alone: (1, 1) -> uniform
        let p: Vec<f32> = router.forward(z, None).probs.into_data().try_to_vec::<f32>().unwrap();
        assert!((p[0] - 0.5).abs() < 1e-6, "{p:?}");
        assert_eq!(router.context_width(), 1);
    }
}
