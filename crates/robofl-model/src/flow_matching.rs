//! Flow-matching action policy (paper, "Flow-Matching Action Policy"; time distribution
//! and time embedding as in InternVLA-A1 / π0):
//!
//! - interpolation `x_t = (1 − t) a + t ε`, target velocity `u_t = ε − a`;
//! - `L_action = MSE_valid(v_θ(x_t, t, c), u_t)` over real action dimensions and
//!   non-padded chunk steps;
//! - `t ~ Beta(1.5, 1) · 0.999 + 0.001`;
//! - inference: explicit Euler from `x_1 ~ N(0, I)` at `t = 1` to `t = 0` in N steps.

use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_distr::{Beta, Distribution, StandardNormal};

/// `x_t = (1 − t) a + t ε` with `t` per sample: `a, ε: (B, H, A)`, `t: (B)`.
pub fn interpolate(actions: Tensor<3>, noise: Tensor<3>, t: Tensor<1>) -> Tensor<3> {
    let t = t.unsqueeze_dims::<3>(&[1, 2]);
    actions * (t.clone().neg().add_scalar(1.0)) + noise * t
}

/// `u_t = ε − a`.
pub fn target_velocity(actions: Tensor<3>, noise: Tensor<3>) -> Tensor<3> {
    noise - actions
}

/// Mean squared error over the entries where `mask` (`(B, H, A)`, 0/1) is 1.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let sq = (pred - target).square() * mask.clone();
    sq.sum() / mask.sum().clamp_min(1.0)
}

/// [`masked_mse`] of each sample over its own masked entries, `(B)`; a sample without one
/// scores 0.
pub fn masked_mse_per_sample(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let [b, _, _] = pred.dims();
    let sq = ((pred - target).square() * mask.clone()).sum_dim(2).sum_dim(1).reshape([b]);
    sq / mask.sum_dim(2).sum_dim(1).reshape([b]).clamp_min(1.0)
}

/// The squared error summed over the entries where `mask` is 1, divided by `count`, the
/// number of such entries in the whole batch: a shard's term, so that the shards' terms
/// add up to the whole batch's [`masked_mse`].
pub fn masked_mse_share(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>, count: usize) -> Tensor<1> {
    ((pred - target).square() * mask).sum().div_scalar(count.max(1) as f32)
}

/// Draws of `t ~ Beta(1.5, 1) · 0.999 + 0.001`.
pub fn sample_time(n: usize, rng: &mut impl Rng) -> Vec<f32> {
    let beta = Beta::new(1.5f64, 1.0).expect("valid Beta parameters");
    (0..n).map(|_| (beta.sample(rng) * 0.999 + 0.001) as f32).collect()
}

/// Standard-normal noise of the given shape, from the host RNG (seeded runs).
pub fn sample_noise<const D: usize>(shape: [usize; D], rng: &mut impl Rng, device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(sample_noise_values(shape.iter().product(), rng), shape), device)
}

/// `n` standard-normal values, the ones [`sample_noise`] would draw from `rng` (so noise
/// drawn per request and stacked equals noise drawn for each alone).
pub fn sample_noise_values(n: usize, rng: &mut impl Rng) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

/// Sinusoidal embedding of the flow time (π0's `create_sinusoidal_pos_embedding`):
/// `period_i = min_period · (max_period / min_period)^(i / (d/2 − 1))`,
/// `emb = [sin(2π t / period), cos(2π t / period)]`, with min/max period 4e-3 / 4.
pub fn time_embedding(t: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    assert!(dim.is_multiple_of(2), "time embedding width must be even");
    let half = dim / 2;
    let (min_p, max_p) = (4e-3f64, 4.0f64);
    let mut out = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let mut sin = Vec::with_capacity(half);
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let frac = if half > 1 { i as f64 / (half - 1) as f64 } else { 0.0 };
            let period = min_p * (max_p / min_p).powf(frac);
            let x = 2.0 * std::f64::consts::PI / period * ti as f64;
            sin.push(x.sin() as f32);
            cos.push(x.cos() as f32);
        }
        out.extend(sin);
        out.extend(cos);
    }
    Tensor::from_data(TensorData::new(out, [t.len(), dim]), device)
}

/// Explicit Euler from `t = 1` to `t = 0` in `steps` steps: `x ← x + Δt · v(x, t)`,
/// `Δt = −1/steps`. `velocity` is called once per step with the current time.
pub fn euler_integrate(
    x1: Tensor<3>,
    steps: usize,
    mut velocity: impl FnMut(Tensor<3>, f32) -> Tensor<3>,
) -> Tensor<3> {
    let dt = -1.0 / steps as f32;
    let mut x = x1;
    for i in 0..steps {
        let t = 1.0 + i as f32 * dt;
        let v = velocity(x.clone(), t);
        x = x + v.mul_scalar(dt);
    }
    x
}
