//! FARD: Foresight-to-Action Routing Distillation (paper, Method §FARD).
//!
//! For every valid module-sample pair `(m, b)` with pooled router distributions
//! `q^U, q^G, q^A` (each over the E experts):
//!
//! `a = Σ_e √(q^U_e q^G_e)`, `q^UG = √(q^U q^G) / a`,
//! `r = a · [1 − H(q^UG) / log E]_+`,
//!
//! `L_FARD = mean_m [ 1/|V_m| Σ_{b ∈ V_m} sg(r) · JS(sg(q^UG), q^A) ]`,
//!
//! averaged over modules with a non-empty valid set (zero if none). Entropy and JS use
//! natural logarithms; `PROBABILITY_FLOOR` keeps the logarithms finite.

use burn::tensor::{Device, Tensor, TensorData};

/// The numerical floor under probabilities inside logarithms and divisions (the paper's
/// "numerical probability floors omitted for clarity").
pub const PROBABILITY_FLOOR: f32 = 1e-8;

/// λ_FARD (paper, "MoSAIC Configuration").
pub const LAMBDA_FARD: f32 = 0.01;
/// Rounds over which λ_FARD warms up (paper, "MoSAIC Configuration").
pub const FARD_WARMUP_ROUNDS: usize = 10;

/// Pooled router distributions of one module triplet (same layer and projection in the
/// three paths) for a batch, each `(B, E)`, and which samples are valid for it.
#[derive(Clone, Debug)]
pub struct TripletRoutes {
    pub und: Tensor<2>,
    pub gen: Tensor<2>,
    pub act: Tensor<2>,
    /// `b ∈ V_m`: every path has at least one valid pooled position for sample `b`.
    pub valid: Vec<bool>,
}

impl TripletRoutes {
    /// `|V_m|`, the samples that count.
    pub fn valid_samples(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }
}

/// λ_FARD^(τ) for 1-based round `round`: a linear ramp `λ · min(1, τ / W)`, so round 1
/// distils at λ/W and round W onwards at the full λ.
pub fn lambda_fard(round: usize, lambda: f32, warmup_rounds: usize) -> f32 {
    if warmup_rounds == 0 {
        return lambda;
    }
    lambda * (round as f32 / warmup_rounds as f32).min(1.0)
}

fn ln(x: Tensor<2>) -> Tensor<2> {
    x.clamp_min(PROBABILITY_FLOOR).log()
}

/// `KL(p ‖ q)` per row, `(B, 1)`.
fn kl_rows(p: Tensor<2>, q: Tensor<2>) -> Tensor<2> {
    (p.clone() * (ln(p) - ln(q))).sum_dim(1)
}

/// Jensen–Shannon divergence per row with natural logarithms, `(B, 1)`.
pub fn js_divergence(p: Tensor<2>, q: Tensor<2>) -> Tensor<2> {
    let m = (p.clone() + q.clone()).mul_scalar(0.5);
    (kl_rows(p, m.clone()) + kl_rows(q, m)).mul_scalar(0.5)
}

/// Shannon entropy per row, natural logarithm, `(B, 1)`.
pub fn entropy(p: Tensor<2>) -> Tensor<2> {
    (p.clone() * ln(p)).sum_dim(1).neg()
}

/// The geometric-mean teacher `q^UG` and its reliability `r`, both detached:
/// `((B, E), (B, 1))`.
pub fn teacher_and_reliability(q_und: Tensor<2>, q_gen: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
    let experts = q_und.dims()[1];
    let root = (q_und.detach() * q_gen.detach()).clamp_min(0.0).sqrt();
    let agreement = root.clone().sum_dim(1);
    let teacher = root / agreement.clone().clamp_min(PROBABILITY_FLOOR);
    let concentration =
        (entropy(teacher.clone()).div_scalar((experts as f32).ln()).neg().add_scalar(1.0)).clamp_min(0.0);
    (teacher, agreement * concentration)
}

/// Per-sample FARD terms `sg(r) · JS(sg(q^UG), q^A)`, `(B, 1)`.
pub fn fard_terms(routes: &TripletRoutes) -> Tensor<2> {
    let (teacher, reliability) = teacher_and_reliability(routes.und.clone(), routes.gen.clone());
    reliability * js_divergence(teacher, routes.act.clone())
}

/// `L_FARD` over the module triplets of one batch. Needs E ≥ 2 (log E normalises the
/// entropy).
pub fn fard_loss(triplets: &[TripletRoutes], device: &Device) -> Tensor<1> {
    let counted = triplets.iter().filter(|t| t.valid_samples() > 0).count();
    let own: Vec<(&TripletRoutes, usize)> = triplets.iter().map(|t| (t, t.valid_samples())).collect();
    fard_loss_share(&own, counted, device)
}

/// The share of one shard's samples in `L_FARD` (the mean over triplets of each
/// triplet's mean over valid samples): each triplet of the shard with its valid samples
/// in the whole batch, and `counted`, the whole batch's triplets with any. The shards'
/// shares add up to the whole batch's loss.
pub fn fard_loss_share(triplets: &[(&TripletRoutes, usize)], counted: usize, device: &Device) -> Tensor<1> {
    let mut per_module = Vec::new();
    for &(t, total) in triplets {
        if t.valid_samples() == 0 {
            continue;
        }
        let mask: Vec<f32> = t.valid.iter().map(|v| if *v { 1.0 } else { 0.0 }).collect();
        let mask = Tensor::<2>::from_data(TensorData::new(mask, [t.valid.len(), 1]), device);
        per_module.push((fard_terms(t) * mask).sum().div_scalar(total as f32));
    }
    if per_module.is_empty() {
        return Tensor::zeros([1], device);
    }
    Tensor::cat(per_module, 0).sum().div_scalar(counted as f32)
}
