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
    let [b, t, e] = probs.dims();
    assert_eq!(valid.len(), b * t, "one mask entry per token");
    let device = probs.device();
    let rows = probs.reshape([b * t, e]);
    let keep: Vec<f32> = valid.iter().map(|v| if *v { 1.0 } else { 0.0 }).collect();
    let tokens = keep.iter().sum::<f32>().max(1.0);
    let mask = Tensor::<2>::from_data(TensorData::new(keep.clone(), [b * t, 1]), &device);
    // 1. P_e: mean probability over valid tokens, (1, E)
    let mean_prob = (rows.clone() * mask).sum_dim(0).div_scalar(tokens);
    // 2. f_e: share of the valid tokens' top-k assignments, a constant of the forward
    let (_, idx) = rows.detach().topk_with_indices(top_k.min(e), 1);
    let idx: Vec<i64> = idx.into_data().convert::<i64>().try_to_vec::<i64>().expect("index data");
    let mut counts = vec![0f32; e];
    for (row, chunk) in idx.chunks(top_k.min(e)).enumerate() {
        if keep[row] > 0.0 {
            for &j in chunk {
                counts[j as usize] += 1.0;
            }
        }
    }
    let assignments = tokens * top_k.min(e) as f32;
    let share: Vec<f32> = counts.iter().map(|c| c / assignments).collect();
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
