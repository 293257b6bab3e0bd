//! Seeded host-side initialisation. burn's device RNG is global; initialising on the host
//! from a per-module seed keeps a model bit-identical for the same config and seed,
//! whatever else ran before.

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seed derived from a parent seed and a module path, so every module draws from its
/// own stream and adding a module does not shift the others.
pub fn derive_seed(seed: u64, path: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in path.as_bytes() {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Uniform(−bound, bound) values.
pub fn uniform(n: usize, bound: f32, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.gen_range(-bound..=bound)).collect()
}

/// PyTorch's `kaiming_uniform_(a = √5)` bound, the default of `nn.Linear` and of PEFT's
/// LoRA A: `gain · √(3 / fan_in)` with `gain = √(2 / (1 + 5))`, i.e. `1 / √fan_in`.
pub fn kaiming_uniform_bound(fan_in: usize) -> f32 {
    1.0 / (fan_in as f32).sqrt()
}

pub fn tensor<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}
