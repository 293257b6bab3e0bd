//! The selection router of one adapted projection (paper, "Routed Expert Integration"):
//! dense probabilities `p = softmax(W_r z)` over the E experts — the pre-top-k
//! distribution pooled into `q^P` — and the renormalised top-k weights
//! `π_e = p_e 1[e ∈ topk(p)] / Σ_{j ∈ topk(p)} p_j` that mix the experts.

use burn::module::{Module, Param};
use burn::tensor::{activation, Device, IndexingUpdateOp, Tensor};

use crate::init;

#[derive(Module, Debug)]
pub struct Router {
    /// `(E, d_in)`, no bias.
    pub weight: Param<Tensor<2>>,
    #[module(skip)]
    pub top_k: usize,
}

pub struct RouterOutput {
    /// Dense pre-top-k probabilities, `(N, E)`.
    pub probs: Tensor<2>,
    /// Renormalised top-k weights π, `(N, E)`, zero outside the top k.
    pub weights: Tensor<2>,
}

impl Router {
    pub fn new(d_in: usize, experts: usize, top_k: usize, seed: u64, device: &Device) -> Self {
        assert!(top_k >= 1 && top_k <= experts, "top-k must be in 1..=E");
        let w = init::uniform(experts * d_in, init::kaiming_uniform_bound(d_in), seed);
        Router { weight: Param::from_tensor(init::tensor(w, [experts, d_in], device)), top_k }
    }

    pub fn experts(&self) -> usize {
        self.weight.val().dims()[0]
    }

    pub fn forward(&self, z: Tensor<2>) -> RouterOutput {
        let logits = z.matmul(self.weight.val().transpose());
        let probs = activation::softmax(logits, 1);
        let weights = top_k_renormalized(probs.clone(), self.top_k);
        RouterOutput { probs, weights }
    }
}

/// π from dense probabilities: keep the k largest per row, renormalise them to sum to 1.
/// The selection is a constant of the forward; gradients flow through the kept values.
pub fn top_k_renormalized(probs: Tensor<2>, k: usize) -> Tensor<2> {
    let [n, e] = probs.dims();
    if k >= e {
        return probs;
    }
    let (_, idx) = probs.clone().detach().topk_with_indices(k, 1);
    let device = probs.device();
    let mask = Tensor::<2>::zeros([n, e], &device).scatter(
        1,
        idx,
        Tensor::ones([n, k], &device),
        IndexingUpdateOp::Assign,
    );
    let kept = probs * mask;
    let total = kept.clone().sum_dim(1);
    kept / total
}
