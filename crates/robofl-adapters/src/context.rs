//! Per-forward state that modules share: the dropout RNG, whether dropout is active, and
//! the router probabilities recorded for pooling.

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::module_path::ModulePath;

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
}

impl ForwardContext {
    pub fn train(seed: u64) -> Self {
        Self::new(seed, true)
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

    pub fn record_route(&mut self, module: ModulePath, probs: Tensor<3>, active: Tensor<3>) {
        self.routes.push(RouteRecord { module, probs, active });
    }
}
