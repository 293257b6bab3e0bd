//! Rank-constrained conversion of weighted sums of LoRA residuals, `Π_r(Σ_i w_i ΔW_i)`
//! with `ΔW_i = γ B_i A_i` (paper, Eq. "PCEA global conversion" and "Personalized Adapter
//! Redistribution"). `Π_r` is the truncated SVD (Eckart–Young optimal in Frobenius norm).
//!
//! The dense `d_out × d_in` matrix is never formed. With `U = [w_1 γ B_1 | … | w_n γ B_n]`
//! (`d_out × R`) and `V = [A_1; …; A_n]` (`R × d_in`), `Σ_i w_i ΔW_i = U V`, and with the
//! polar factors `U = Q_u H_u`, `Vᵀ = Q_v H_v` (`H_u = (UᵀU)^½`, `H_v = (VVᵀ)^½`, both
//! `R × R`; `Q_u`, `Q_v` orthonormal on their ranges):
//!
//! 1. the Gram matrices `UᵀU`, `VVᵀ` and their square roots (symmetric eigendecompositions);
//! 2. the SVD of the small core `K = H_u H_v = X S Yᵀ`, so `UV = (Q_u X) S (Q_v Y)ᵀ`;
//! 3. the singular vectors without forming `Q_u`, `Q_v` or inverting anything:
//!    `Q_u x_k = U H_v y_k / s_k` and `Q_v y_k = Vᵀ H_u x_k / s_k`, so the LoRA factors
//!    with the same γ are `B_k = U H_v y_k / √(s_k γ)` and `A_k = (Vᵀ H_u x_k)ᵀ / √(s_k γ)`,
//!    zero-padded to rank r (a direction whose `s_k` is within round-off of zero,
//!    `s_k ≤ 10⁻⁷ s_1`, is a padding slot).
//!
//! All in f64 on the host (faer): `2 d R²` for the Gram matrices and `2 d R r` for the
//! factors, products of tall matrices only (no Householder QR, no explicit Q).

use faer::Mat;

use crate::tensor_store::HostTensor;

/// LoRA factors of one residual `ΔW = γ B A`: `a` is `(r, d_in)`, `b` is `(d_out, r)`.
#[derive(Clone, Debug, PartialEq)]
pub struct LoraFactors {
    pub a: HostTensor,
    pub b: HostTensor,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LowRankError {
    #[error("nothing to convert: no terms")]
    Empty,
    #[error("term {index}: factor shapes {a:?} and {b:?} do not form a d_out × d_in residual of the others")]
    Shape { index: usize, a: Vec<usize>, b: Vec<usize> },
    #[error("an eigen- or singular value decomposition did not converge")]
    Svd,
}

impl LoraFactors {
    pub fn rank(&self) -> usize {
        self.a.shape[0]
    }

    pub fn d_in(&self) -> usize {
        self.a.shape[1]
    }

    pub fn d_out(&self) -> usize {
        self.b.shape[0]
    }

    /// The dense residual `γ B A` (for tests and small reference computations only).
    pub fn dense(&self, gamma: f64) -> Mat<f64> {
        let a = to_mat(&self.a);
        let b = to_mat(&self.b);
        (&b * &a) * gamma
    }
}

pub fn to_mat(t: &HostTensor) -> Mat<f64> {
    let (rows, cols) = (t.shape[0], t.shape[1]);
    Mat::from_fn(rows, cols, |i, j| t.data[i * cols + j] as f64)
}

pub fn from_mat(m: &Mat<f64>) -> HostTensor {
    let (rows, cols) = (m.nrows(), m.ncols());
    let mut data = Vec::with_capacity(rows * cols);
    for i in 0..rows {
        for j in 0..cols {
            data.push(m[(i, j)] as f32);
        }
    }
    HostTensor::new(vec![rows, cols], data)
}

/// `Π_rank(Σ_i w_i γ B_i A_i)` as LoRA factors of exactly `rank` (zero-padded when the
/// sum has lower rank), for the same scale γ.
pub fn weighted_rank_projection(
    terms: &[(f64, &LoraFactors)],
    gamma: f64,
    rank: usize,
) -> Result<LoraFactors, LowRankError> {
    let first = terms.first().ok_or(LowRankError::Empty)?.1;
    let (d_in, d_out) = (first.d_in(), first.d_out());
    for (index, (_, f)) in terms.iter().enumerate() {
        let ok = f.a.shape.len() == 2
            && f.b.shape.len() == 2
            && f.a.shape[1] == d_in
            && f.b.shape[0] == d_out
            && f.a.shape[0] == f.b.shape[1];
        if !ok {
            return Err(LowRankError::Shape { index, a: f.a.shape.clone(), b: f.b.shape.clone() });
        }
    }
    let total: usize = terms.iter().map(|(_, f)| f.rank()).sum();
    // 1. stacked factors: U (d_out × R) carries the weights and γ, Vᵀ (d_in × R)
    let mut columns = Vec::with_capacity(total);
    for (w, f) in terms {
        columns.extend((0..f.rank()).map(|k| (w * gamma, *f, k)));
    }
    let u = Mat::<f64>::from_fn(d_out, total, |i, c| {
        let (scale, f, k) = columns[c];
        scale * f.b.data[i * f.rank() + k] as f64
    });
    let vt = Mat::<f64>::from_fn(d_in, total, |j, c| {
        let (_, f, k) = columns[c];
        f.a.data[k * d_in + j] as f64
    });
    // 2. Gram matrices, their square roots, the small core and its SVD
    let h_u = psd_sqrt(&(u.transpose() * &u))?;
    let h_v = psd_sqrt(&(vt.transpose() * &vt))?;
    let svd = (&h_u * &h_v).thin_svd().map_err(|_| LowRankError::Svd)?;
    let s = svd.S().column_vector();
    let keep = rank.min(s.nrows());
    let largest = if s.nrows() > 0 { s[0].max(0.0) } else { 0.0 };
    // 3. s_k-scaled singular vectors of the kept directions only
    let left = &u * (&h_v * svd.V().subcols(0, keep));
    let right = &vt * (&h_u * svd.U().subcols(0, keep));
    let mut a = Mat::<f64>::zeros(rank, d_in);
    let mut b = Mat::<f64>::zeros(d_out, rank);
    for k in 0..keep {
        let resolved = s[k] > ROUND_OFF * largest; // false for NaN too
        if !resolved {
            continue;
        }
        let scale = 1.0 / (s[k] * gamma).sqrt();
        for i in 0..d_out {
            b[(i, k)] = left[(i, k)] * scale;
        }
        for j in 0..d_in {
            a[(k, j)] = right[(j, k)] * scale;
        }
    }
    Ok(LoraFactors { a: from_mat(&a), b: from_mat(&b) })
}

/// Singular values at most this fraction of the largest are round-off of a zero: the
/// Gram route resolves `s_k` to about `√ε s_1`.
const ROUND_OFF: f64 = 1e-7;

/// The square root of a symmetric positive semi-definite matrix (negative round-off in its
/// eigenvalues clamped to zero).
fn psd_sqrt(gram: &Mat<f64>) -> Result<Mat<f64>, LowRankError> {
    let eigen = gram.self_adjoint_eigen(faer::Side::Lower).map_err(|_| LowRankError::Svd)?;
    let (p, lambda) = (eigen.U(), eigen.S().column_vector());
    let scaled = Mat::<f64>::from_fn(p.nrows(), p.ncols(), |i, j| p[(i, j)] * lambda[j].max(0.0).sqrt());
    Ok(&scaled * p.transpose())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_factors(rng: &mut ChaCha8Rng, r: usize, d_in: usize, d_out: usize) -> LoraFactors {
        let mut v = |n: usize| (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect::<Vec<_>>();
        LoraFactors {
            a: HostTensor::new(vec![r, d_in], v(r * d_in)),
            b: HostTensor::new(vec![d_out, r], v(d_out * r)),
        }
    }

    fn frob(m: &Mat<f64>) -> f64 {
        let mut s = 0.0;
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                s += m[(i, j)] * m[(i, j)];
            }
        }
        s.sqrt()
    }

    /// The dense reference: `Σ w_e γ B_e A_e` formed, its rank-r truncation by SVD, and its
    /// singular values.
    fn dense_route(terms: &[(f64, &LoraFactors)], gamma: f64, r: usize) -> (Mat<f64>, Mat<f64>, Vec<f64>) {
        let (d_in, d_out) = (terms[0].1.d_in(), terms[0].1.d_out());
        let mut dense = Mat::<f64>::zeros(d_out, d_in);
        for (w, f) in terms {
            dense += f.dense(gamma) * *w;
        }
        let svd = dense.thin_svd().unwrap();
        let s: Vec<f64> = (0..svd.S().column_vector().nrows()).map(|k| svd.S().column_vector()[k]).collect();
        let mut truncated = Mat::<f64>::zeros(d_out, d_in);
        for (k, sk) in s.iter().enumerate().take(r) {
            truncated += (svd.U().subcols(k, 1) * svd.V().subcols(k, 1).transpose()) * *sk;
        }
        (dense, truncated, s)
    }

    /// Compared with the dense reference: form Σ w_e γ B_e A_e, take its full SVD,
    /// truncate to rank r. Same matrix, and the error equals the Eckart–Young bound
    /// `√(Σ_{i>r} σ_i²)`.
    #[test]
    fn factored_conversion_matches_dense_truncated_svd() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (r, d_in, d_out, gamma) = (3, 17, 11, 2.0);
        let experts: Vec<LoraFactors> = (0..4).map(|_| random_factors(&mut rng, r, d_in, d_out)).collect();
        let weights = [0.1, 0.4, 0.3, 0.2];
        let terms: Vec<(f64, &LoraFactors)> = weights.iter().copied().zip(experts.iter()).collect();
        let got = weighted_rank_projection(&terms, gamma, r).unwrap();
        assert_eq!((got.rank(), got.d_in(), got.d_out()), (r, d_in, d_out));

        let (dense, truncated, s) = dense_route(&terms, gamma, r);
        let ours = got.dense(gamma);
        let diff = frob(&(&ours - &truncated)) / frob(&truncated);
        assert!(diff < 1e-5, "relative difference to dense Π_r: {diff}");
        let tail: f64 = s[r..].iter().map(|v| v * v).sum::<f64>().sqrt();
        let err = frob(&(&dense - &ours));
        assert!((err - tail).abs() / tail < 1e-5, "error {err} vs Eckart–Young bound {tail}");
    }

    /// At the shape of a real round (E = 8 experts of rank 16, so R = 128 ≫ r) the factored
    /// route equals the dense truncated SVD, and freshly initialised experts (B = 0) give
    /// zero factors, not NaN.
    #[test]
    fn eight_rank_16_experts_match_the_dense_route_and_zero_experts_give_zero() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (r, d_in, d_out, gamma) = (16, 160, 144, 2.0);
        let experts: Vec<LoraFactors> = (0..8).map(|_| random_factors(&mut rng, r, d_in, d_out)).collect();
        let terms: Vec<(f64, &LoraFactors)> =
            experts.iter().enumerate().map(|(e, f)| ((e + 1) as f64 / 36.0, f)).collect();
        let got = weighted_rank_projection(&terms, gamma, r).unwrap();
        let (_, truncated, _) = dense_route(&terms, gamma, r);
        let diff = frob(&(&got.dense(gamma) - &truncated)) / frob(&truncated);
        assert!(diff < 1e-6, "relative difference to dense Π_r: {diff}");

        let zero = |f: &LoraFactors| LoraFactors {
            a: f.a.clone(),
            b: HostTensor::new(f.b.shape.clone(), vec![0.0; f.b.numel()]),
        };
        let fresh: Vec<LoraFactors> = experts.iter().map(zero).collect();
        let terms: Vec<(f64, &LoraFactors)> = fresh.iter().map(|f| (0.125, f)).collect();
        let got = weighted_rank_projection(&terms, gamma, r).unwrap();
        assert!(got.a.data.iter().chain(&got.b.data).all(|v| *v == 0.0));
    }

    /// A sum of rank lower than r is reproduced exactly and padded with zero rank slots.
    #[test]
    fn low_rank_sums_are_exact_and_padded() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let f = random_factors(&mut rng, 2, 9, 7);
        let got = weighted_rank_projection(&[(0.5, &f), (0.5, &f)], 2.0, 4).unwrap();
        assert_eq!(got.rank(), 4);
        let diff = frob(&(&got.dense(2.0) - &f.dense(2.0)));
        assert!(diff < 1e-5, "{diff}");
        assert!(
            got.a.data[2 * 9..].iter().all(|&v| v.abs() < 1e-6),
            "rank slots past the true rank are zero"
        );
    }

    #[test]
    fn mismatched_terms_are_refused() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let f = random_factors(&mut rng, 2, 9, 7);
        let g = random_factors(&mut rng, 2, 8, 7);
        assert!(matches!(
            weighted_rank_projection(&[(1.0, &f), (1.0, &g)], 1.0, 2),
            Err(LowRankError::Shape { index: 1, .. })
        ));
        assert_eq!(weighted_rank_projection(&[], 1.0, 2), Err(LowRankError::Empty));
    }
}
