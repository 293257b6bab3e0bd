//! One test per equation of the model layer, against `tests/reference/equations.py`
//! (its printed output: `tests/reference/equations.out`).

mod common;

use burn::module::{Module, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use common::{assert_close, values};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_model::flow_matching::{self, interpolate, masked_mse, target_velocity};
use robofl_model::norm::RmsNorm;
use robofl_model::optim::{clip_factor, global_grad_norm, AdamW, OptimConfig};

fn t3(v: &[f32], shape: [usize; 3], d: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), d)
}

/// `x_t = (1 − t) a + t ε`, `u_t = ε − a`, MSE over real dims and valid steps.
#[test]
fn flow_matching_interpolation_target_and_masked_loss() {
    let d = Device::flex();
    let a = t3(&[0.5, -0.5, 1.0, 0.0], [1, 2, 2], &d);
    let eps = t3(&[0.1, 0.2, -0.3, 0.4], [1, 2, 2], &d);
    let x_t = interpolate(a.clone(), eps.clone(), Tensor::from_floats([0.25], &d));
    assert_close(&values(x_t), &[0.4, -0.325, 0.675, 0.1], 1e-6);
    let u = target_velocity(a, eps);
    assert_close(&values(u.clone()), &[-0.4, 0.7, -1.3, 0.4], 1e-6);
    let pred = t3(&[0.0, 1.0, -1.0, 0.5], [1, 2, 2], &d);
    let mask = t3(&[1.0, 0.0, 1.0, 0.0], [1, 2, 2], &d);
    assert_close(&values(masked_mse(pred, u, mask)), &[0.12500000000000003], 1e-6);
}

/// The same MSE per sample, over each sample's own valid entries (router assignment
/// compares forwards sample by sample); a sample with none scores 0. By hand: sample 0 as
/// above, (0.4² + 0.3²) / 2 = 0.125; sample 1, three unit errors / 3 = 1; sample 2 masked out.
#[test]
fn masked_mse_per_sample_divides_by_each_samples_valid_entries() {
    let d = Device::flex();
    #[rustfmt::skip]
    let pred = t3(&[0.0, 1.0, -1.0, 0.5,  1.0, 1.0, 1.0, 1.0,  3.0, 3.0, 3.0, 3.0], [3, 2, 2], &d);
    #[rustfmt::skip]
    let target = t3(&[-0.4, 0.7, -1.3, 0.4,  0.0, 0.0, 0.0, 0.0,  0.0, 0.0, 0.0, 0.0], [3, 2, 2], &d);
    #[rustfmt::skip]
    let mask = t3(&[1.0, 0.0, 1.0, 0.0,  1.0, 1.0, 1.0, 0.0,  0.0, 0.0, 0.0, 0.0], [3, 2, 2], &d);
    let per_sample = flow_matching::masked_mse_per_sample(pred, target, mask);
    assert_close(&values(per_sample), &[0.125, 1.0, 0.0], 1e-6);
}

/// π0's sinusoidal time embedding, min/max period 4e-3 / 4.
#[test]
fn time_embedding_matches_posemb_sincos() {
    let e = values(flow_matching::time_embedding(&[0.3, 0.9], 8, &Device::flex()));
    #[rustfmt::skip]
    let want = [
        -8.231854820561931e-14, -8.821170837680472e-15, -1.0, 0.45399049973954675, 1.0, -1.0, 7.044813998280222e-16, 0.8910065241883679,
        -7.64253880344339e-14, -2.646351251304142e-14, 1.0, 0.9876883405951378, 1.0, -1.0, -3.001622619184192e-15, 0.15643446504023092,
    ];
    // t enters as f32 (0.3 + 1.2e-8): at the shortest period (4e-3) that shifts the phase by ~2e-5.
    assert_close(&e, &want, 5e-5);
}

/// `t ~ Beta(1.5, 1) · 0.999 + 0.001`: support and first two moments (mean 0.6004,
/// variance 0.0684344) over 200k draws.
#[test]
fn flow_time_follows_the_shifted_beta() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let t = flow_matching::sample_time(200_000, &mut rng);
    assert!(t.iter().all(|&v| (0.001..=1.0).contains(&v)));
    let n = t.len() as f64;
    let mean = t.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = t.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    assert!((mean - 0.6004).abs() < 0.003, "mean {mean}");
    assert!((var - 0.06843435428571429).abs() < 0.002, "var {var}");
}

/// Explicit Euler from t = 1 to 0: with v = x (linear ODE) ten steps give x · (1 − 0.1)^10.
#[test]
fn euler_integrates_from_one_to_zero() {
    let d = Device::flex();
    let mut times = Vec::new();
    let x = flow_matching::euler_integrate(Tensor::<3>::ones([1, 1, 1], &d), 10, |x, t| {
        times.push(t);
        x
    });
    assert_close(&values(x), &[0.9f64.powi(10)], 1e-6);
    let want: Vec<f64> = (0..10).map(|i| 1.0 - 0.1 * i as f64).collect();
    assert_close(&times, &want, 1e-6);
}

/// Linear warmup then cosine decay (openpi's CosineDecaySchedule).
#[test]
fn schedule_warms_up_then_decays_by_cosine() {
    let c =
        OptimConfig { lr: 1e-4, final_lr: 1e-5, warmup_steps: 10, decay_steps: 100, ..Default::default() };
    let got: Vec<f32> = [0, 5, 10, 55, 100, 150].iter().map(|&s| c.lr_at(s) as f32).collect();
    assert_close(&got, &[9.090909090909091e-06, 5.454545454545455e-05, 1e-4, 5.5e-05, 1e-05, 1e-05], 1e-10);
}

/// The paper's optimizer settings are the defaults.
#[test]
fn optimizer_defaults_are_the_papers() {
    let c = OptimConfig::default();
    assert_eq!(
        (c.lr, c.final_lr, c.beta1, c.beta2, c.eps, c.weight_decay),
        (1e-4, 1e-5, 0.9, 0.95, 1e-8, 0.01)
    );
    assert_eq!(c.max_grad_norm, Some(1.0));
    assert_eq!((c.warmup_steps, c.decay_steps), (2_500, 50_000));
}

#[derive(Module, Debug)]
struct Probe {
    p: Param<Tensor<1>>,
}

/// Two AdamW steps (torch.optim.AdamW semantics) at a constant lr of 1e-2.
#[test]
fn adamw_matches_torch_semantics() {
    let d = Device::flex().autodiff();
    let mut probe = Probe { p: Param::from_tensor(Tensor::from_floats([0.5, -1.0, 2.0], &d).require_grad()) };
    let config =
        OptimConfig { lr: 1e-2, final_lr: 1e-2, warmup_steps: 0, max_grad_norm: None, ..Default::default() };
    let mut opt = AdamW::new(config);
    for g in [[0.1f32, -0.2, 0.3], [-0.05, 0.4, 0.1]] {
        // loss = Σ g_i p_i has gradient g.
        let loss = (probe.p.val() * Tensor::from_floats(g, &d)).sum();
        let grads = GradientsParams::from_grads(loss.backward(), &probe);
        probe = opt.step(probe, grads).0;
    }
    assert_close(
        &values(probe.p.val()),
        &[0.48721731186116685, -0.9934347498906883, 1.9808014042791149],
        1e-6,
    );
}

#[derive(Module, Debug)]
struct Pair {
    a: Param<Tensor<1>>,
    b: Param<Tensor<2>>,
}

/// Global-norm clipping: ‖(3, 0, 0, 4)‖ = 5, factor 1 / (5 + 1e-6).
#[test]
fn clipping_uses_the_global_norm_over_all_parameters() {
    let d = Device::flex().autodiff();
    let pair = Pair {
        a: Param::from_tensor(Tensor::from_floats([0.0, 0.0], &d).require_grad()),
        b: Param::from_tensor(Tensor::<2>::zeros([2, 1], &d).require_grad()),
    };
    let loss = (pair.a.val() * Tensor::from_floats([3.0, 0.0], &d)).sum()
        + (pair.b.val() * Tensor::<2>::from_floats([[0.0], [4.0]], &d)).sum();
    let grads = GradientsParams::from_grads(loss.backward(), &pair);
    let norm = global_grad_norm(&pair, &grads);
    assert!((norm - 5.0).abs() < 1e-6);
    assert!((clip_factor(norm, Some(1.0)) - 0.199999960000008).abs() < 1e-12);
    assert_eq!(clip_factor(0.5, Some(1.0)), 1.0);
}

#[test]
fn rms_norm_matches_reference() {
    let d = Device::flex();
    let mut n = RmsNorm::new(4, 1e-6, &d);
    n.weight = Param::from_tensor(Tensor::from_floats([1.0, 0.5, 2.0, -1.0], &d));
    let y = n.forward(t3(&[1.0, -2.0, 3.0, 0.5], [1, 1, 4], &d));
    assert_close(
        &values(y),
        &[0.5298128684663219, -0.5298128684663219, 3.1788772107979315, -0.26490643423316096],
        1e-6,
    );
}
