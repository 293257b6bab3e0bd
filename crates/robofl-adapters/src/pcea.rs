//! PCEA: Path-Consensus Expert Aggregation (paper, Method §PCEA).
//!
//! During server training every valid sample of a module triplet `m` (one layer and
//! projection, in the U, G and A paths) contributes detached, unnormalised
//! Hellinger-barycenter evidence
//!
//! `g_{m,b,e} = ((√q^U_e + √q^G_e + √q^A_e) / 3)²`.
//!
//! Summed over a round: `s_{m,e} = Σ_b g`, `w_{m,e} = s_{m,e} / Σ_j s_{m,j}`,
//! `ā_m = Σ_e s_{m,e} / N_m`. Over the observed triplets `M`:
//!
//! `w̄_e = Σ_m ā_m w_{m,e} / Σ_m ā_m`,
//! `w̃_{m,e} = (√w_{m,e} + √w̄_e)² / Σ_j (√w_{m,j} + √w̄_j)²`.
//!
//! Matched U/G/A modules share `w̃_m`; eligible triplets without evidence use `w̄`; the
//! unmatched state projection is aggregated uniformly. Empty evidence is an error.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Evidence of one module triplet, accumulated over a round.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TripletEvidence {
    /// `s_{m,e}`.
    pub sums: Vec<f64>,
    /// `N_m`, the valid sample occurrences.
    pub samples: u64,
}

/// Evidence of every module triplet, keyed by triplet (`layers.3.self_attn.q_proj`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    pub experts: usize,
    pub triplets: BTreeMap<String, TripletEvidence>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PceaError {
    #[error("PCEA needs routing evidence, but no module triplet observed a valid sample this round")]
    EmptyEvidence,
    #[error("evidence for '{triplet}' has {found} experts, expected {expected}")]
    Experts { triplet: String, expected: usize, found: usize },
}

/// `g_{m,b,e}` for one sample from its three pooled distributions.
pub fn hellinger_barycenter(q_und: &[f64], q_gen: &[f64], q_act: &[f64]) -> Vec<f64> {
    q_und
        .iter()
        .zip(q_gen)
        .zip(q_act)
        .map(|((u, g), a)| ((u.max(0.0).sqrt() + g.max(0.0).sqrt() + a.max(0.0).sqrt()) / 3.0).powi(2))
        .collect()
}

impl Evidence {
    pub fn new(experts: usize) -> Self {
        Evidence { experts, triplets: BTreeMap::new() }
    }

    /// Add one valid sample of `triplet`.
    pub fn add(&mut self, triplet: &str, q_und: &[f64], q_gen: &[f64], q_act: &[f64]) {
        let g = hellinger_barycenter(q_und, q_gen, q_act);
        let entry = self
            .triplets
            .entry(triplet.to_string())
            .or_insert_with(|| TripletEvidence { sums: vec![0.0; g.len()], samples: 0 });
        for (s, v) in entry.sums.iter_mut().zip(g) {
            *s += v;
        }
        entry.samples += 1;
    }

    /// Fold another rank's (or step's) evidence into this one.
    pub fn merge(&mut self, other: &Evidence) {
        for (k, t) in &other.triplets {
            let entry = self
                .triplets
                .entry(k.clone())
                .or_insert_with(|| TripletEvidence { sums: vec![0.0; t.sums.len()], samples: 0 });
            for (s, v) in entry.sums.iter_mut().zip(&t.sums) {
                *s += v;
            }
            entry.samples += t.samples;
        }
    }
}

/// PCEA's weights for one round.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PceaWeights {
    /// `w̄`, the agreement-weighted global weights.
    pub global: Vec<f64>,
    /// `w̃_m` of every observed triplet.
    pub triplets: BTreeMap<String, Vec<f64>>,
    /// `ā_m` of every observed triplet.
    pub agreement: BTreeMap<String, f64>,
}

impl PceaWeights {
    /// The weights of a triplet: its own `w̃` when observed, `w̄` otherwise.
    pub fn for_triplet(&self, triplet: &str) -> &[f64] {
        self.triplets.get(triplet).map(Vec::as_slice).unwrap_or(&self.global)
    }
}

/// `w`, `ā`, `w̄` and `w̃` from a round's evidence.
pub fn pcea_weights(evidence: &Evidence) -> Result<PceaWeights, PceaError> {
    let e = evidence.experts;
    let mut local = BTreeMap::new();
    let mut agreement = BTreeMap::new();
    for (name, t) in &evidence.triplets {
        if t.sums.len() != e {
            return Err(PceaError::Experts { triplet: name.clone(), expected: e, found: t.sums.len() });
        }
        let total: f64 = t.sums.iter().sum();
        if t.samples == 0 || total <= 0.0 {
            continue;
        }
        local.insert(name.clone(), t.sums.iter().map(|s| s / total).collect::<Vec<f64>>());
        agreement.insert(name.clone(), total / t.samples as f64);
    }
    if local.is_empty() {
        return Err(PceaError::EmptyEvidence);
    }
    let mass: f64 = agreement.values().sum();
    let mut global = vec![0.0; e];
    for (name, w) in &local {
        for (g, v) in global.iter_mut().zip(w) {
            *g += agreement[name] * v / mass;
        }
    }
    let triplets = local
        .iter()
        .map(|(name, w)| {
            let raw: Vec<f64> = w.iter().zip(&global).map(|(a, b)| (a.sqrt() + b.sqrt()).powi(2)).collect();
            let z: f64 = raw.iter().sum();
            (name.clone(), raw.iter().map(|v| v / z).collect())
        })
        .collect();
    Ok(PceaWeights { global, triplets, agreement })
}

/// `1/E` for every expert: vanilla MoSAIC's conversion and the state projection's.
pub fn uniform_weights(experts: usize) -> Vec<f64> {
    vec![1.0 / experts as f64; experts]
}
