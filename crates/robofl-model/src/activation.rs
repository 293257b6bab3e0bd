//! Softmax and SiLU whose backward reuses the forward's values.
//!
//! Under autodiff the engine decomposes softmax into max, sub, exp, sum and div, and its
//! exp and sigmoid backward steps evaluate exp again from the saved input: every masked
//! attention score and every MLP activation paid two or three `exp` calls per training
//! step (a third of the tiny preset's step went to `exp`). Here the value is computed
//! once, outside the graph, by the engine's fused kernel, and the graph is given an
//! expression that equals that value exactly and has the right derivative:
//!
//! - softmax: `y = p + p ⊙ δ − p ⊙ Σ_dim (p ⊙ δ)` with `p` the detached softmax and
//!   `δ = x − detach(x)` (zero in value), so `∂y/∂x · g = p ⊙ (g − Σ g ⊙ p)`;
//! - SiLU: `y = x̄ σ̄ + δ ⊙ (σ̄ + x̄ σ̄ (1 − σ̄))` with `x̄ = detach(x)`, `σ̄ = σ(x̄)`, so
//!   `∂y/∂x = σ + x σ (1 − σ)`.
//!
//! Without autodiff both are the engine's plain (fused) operations.

use burn::tensor::{activation, Tensor};

/// `softmax(x)` along `dim`.
pub fn softmax<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    if !x.is_autodiff() {
        return activation::softmax(x, dim);
    }
    let p = activation::softmax(x.clone().inner(), dim);
    let delta = x.clone() - x.detach();
    let p_delta = delta * p.clone();
    let mean_shift = p_delta.clone().sum_dim(dim) * p.clone();
    p_delta - mean_shift + p
}

/// `silu(x) = x σ(x)`.
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !x.is_autodiff() {
        return activation::silu(x);
    }
    let plain = x.clone().inner();
    let sigma = activation::sigmoid(plain.clone());
    let value = plain.clone() * sigma.clone();
    let slope = sigma.clone() + value.clone() * sigma.neg().add_scalar(1.0);
    let delta = x.clone() - x.detach();
    delta * slope + value
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    }

    /// Values and gradients (under a non-uniform upstream gradient) agree with the
    /// engine's own softmax and SiLU, masked scores (−1e9) and a fully masked row included.
    #[test]
    fn values_and_gradients_match_the_engines_operations() {
        let d = Device::flex().autodiff();
        let scores: Vec<f32> = vec![
            0.3, -1.2, 2.0, 0.7, -1.0e9, 0.1, // one masked key
            -1.0e9, -1.0e9, -1.0e9, -1.0e9, -1.0e9, -1.0e9, // fully masked row
            5.0, 4.0, -3.0, 0.0, 1.5, -0.5,
        ];
        let weights: Vec<f32> = (0..18).map(|i| ((i * 7) % 5) as f32 - 2.0).collect();
        let w = Tensor::<2>::from_data(TensorData::new(weights, [3, 6]), &d);
        type Op = fn(Tensor<2>) -> Tensor<2>;
        let pairs: [(Op, Op); 2] =
            [(|x| softmax(x, 1), |x| activation::softmax(x, 1)), (silu, activation::silu)];
        for (ours, engines) in pairs {
            let run = |f: Op| {
                let x = Tensor::<2>::from_data(TensorData::new(scores.clone(), [3, 6]), &d).require_grad();
                let y = f(x.clone());
                let grads = (y.clone() * w.clone()).sum().backward();
                (vals(y), vals(x.grad(&grads).unwrap()))
            };
            let ((y, g), (y_want, g_want)) = (run(ours), run(engines));
            // The fused kernel multiplies by 1/Σ where the decomposition divides: 1 ulp.
            for (a, b) in y.iter().zip(&y_want) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1e-3), "value {a} vs {b}");
            }
            for (a, b) in g.iter().zip(&g_want) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "gradient {a} vs {b}");
            }
        }
    }
}
