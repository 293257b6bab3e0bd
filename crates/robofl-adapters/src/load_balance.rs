//! The module-level auxiliary load-balancing loss `L_aux` (paper, MoSAIC objective;
//! λ_aux = 0.001), in the Switch-Transformer form the paper cites:
//!
//! `L_aux,m = E · Σ_e f_{m,e} P_{m,e}`,
//!
//! with `P_{m,e}` the mean dense router probability of expert `e` over the module's valid
//! tokens and `f_{m,e}` the fraction of top-k assignments that went to `e` (each token
//! makes k assignments). It equals 1 for a perfectly balanced router; `L_aux` is its mean
//! over the modules. Gradients flow through `P` only (`f` counts discrete choices).

use burn::tensor::{Tensor, TensorData};

/// λ_aux (paper, "MoSAIC Configuration").
pub const LAMBDA_AUX: f32 = 0.001;

/// `L_aux,m` for one module from its dense probabilities `probs: (B, T, E)`, the
/// row-major token mask `valid` of length `B·T` (true for tokens that count) and the
/// routing top-k.
pub fn module_load_balance(probs: Tensor<3>, valid: &[bool], top_k: usize) -> Tensor<1> {
    let assigned = Assignments::of(&probs, valid, top_k);
    load_balance_share(probs, valid, &assigned, top_k)
}

/// The host part of `L_aux,m`: how many tokens count and how many of their top-k
/// assignments went to each expert (a constant of the forward).
#[derive(Clone, Debug, PartialEq)]
pub struct Assignments {
    pub tokens: usize,
    pub per_expert: Vec<usize>,
}

impl Assignments {
    pub fn of(probs: &Tensor<3>, valid: &[bool], top_k: usize) -> Self {
        let [b, t, e] = probs.dims();
        assert_eq!(valid.len(), b * t, "one mask entry per token");
        let k = top_k.min(e);
        let (_, idx) = probs.clone().reshape([b * t, e]).detach().topk_with_indices(k, 1);
        let idx: Vec<i64> = idx.into_data().convert::<i64>().try_to_vec::<i64>().expect("index data");
        let mut per_expert = vec![0; e];
        for (row, chunk) in idx.chunks(k).enumerate() {
            if valid[row] {
                for &j in chunk {
                    per_expert[j as usize] += 1;
                }
            }
        }
        Assignments { tokens: valid.iter().filter(|v| **v).count(), per_expert }
    }

    /// The assignments of several shards of one batch together.
    pub fn sum(parts: &[Assignments]) -> Option<Assignments> {
        parts.iter().cloned().reduce(|mut a, b| {
            a.tokens += b.tokens;
            a.per_expert.iter_mut().zip(b.per_expert).for_each(|(x, y)| *x += y);
            a
        })
    }
}

/// The share of `probs`' valid tokens in `L_aux,m = E · Σ_e f_e P_e`, where `whole`
/// counts the tokens and assignments of the whole batch `probs` is a shard of: `f_e`
/// from `whole`, and `P_e`'s sum over this shard's tokens divided by all the batch's.
/// The shards' shares add up to the whole batch's `L_aux,m`.
pub fn load_balance_share(probs: Tensor<3>, valid: &[bool], whole: &Assignments, top_k: usize) -> Tensor<1> {
    let [b, t, e] = probs.dims();
    assert_eq!(valid.len(), b * t, "one mask entry per token");
    let device = probs.device();
    let keep: Vec<f32> = valid.iter().map(|v| if *v { 1.0 } else { 0.0 }).collect();
    let tokens = whole.tokens.max(1) as f32;
    let mask = Tensor::<2>::from_data(TensorData::new(keep, [b * t, 1]), &device);
    // 1. this shard's part of P_e: probabilities summed over its valid tokens, (1, E)
    let mean_prob = (probs.reshape([b * t, e]) * mask).sum_dim(0).div_scalar(tokens);
    // 2. f_e: share of the whole batch's top-k assignments
    let assignments = tokens * top_k.min(e) as f32;
    let share: Vec<f32> = whole.per_expert.iter().map(|c| *c as f32 / assignments).collect();
    let share = Tensor::<2>::from_data(TensorData::new(share, [1, e]), &device);
    (mean_prob * share).sum().mul_scalar(e as f32)
}

/// `L_aux`: the mean of [`module_load_balance`] over `modules` (zero for none).
pub fn load_balance_loss(modules: Vec<Tensor<1>>, device: &burn::tensor::Device) -> Tensor<1> {
    if modules.is_empty() {
        return Tensor::zeros([1], device);
    }
    let n = modules.len();
    Tensor::cat(modules, 0).sum().div_scalar(n as f32)
}
