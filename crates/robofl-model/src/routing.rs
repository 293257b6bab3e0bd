//! Routing summaries of one forward: the pooled pre-top-k distributions `q^P` per module
//! triplet and sample (paper, Method §FARD / §PCEA), and the load-balancing loss.
//!
//! Pooling masks (paper, "Routed Expert Integration"):
//! - U: valid observation and language positions;
//! - G: valid visual positions;
//! - A: every action position, excluding the state token.
//!
//! A module triplet is one layer and projection in the three paths
//! (`layers.3.und.self_attn.q_proj`, `layers.3.gen.…`, `layers.3.act.…` form the
//! triplet `layers.3.self_attn.q_proj`). The state projection has no partners.

use std::collections::BTreeMap;

use burn::tensor::{Tensor, TensorData};
use robofl_adapters::fard::TripletRoutes;
use robofl_adapters::load_balance::{self, Assignments};
use robofl_adapters::{ModulePath, RouteRecord};

use crate::batch::ObservationBatch;

/// Per-token masks of one batch, row-major `(B, T)`.
pub struct PoolingMasks {
    batch: usize,
    /// U tokens pooled into q^U.
    pub und: Vec<bool>,
    /// G tokens pooled into q^G.
    pub gen: Vec<bool>,
    /// A segment tokens (state, then actions) pooled into q^A: the actions only.
    pub act: Vec<bool>,
    /// Every token of the A segment (the load-balancing loss sees the state token too).
    pub act_all: Vec<bool>,
}

impl PoolingMasks {
    pub fn new(obs: &ObservationBatch, chunk: usize) -> Self {
        let b = obs.batch;
        let mut act = Vec::with_capacity(b * (1 + chunk));
        for _ in 0..b {
            act.push(false);
            act.extend(std::iter::repeat_n(true, chunk));
        }
        PoolingMasks {
            batch: b,
            und: obs.und_valid.concat(),
            gen: obs.gen_valid.concat(),
            act,
            act_all: vec![true; b * (1 + chunk)],
        }
    }

    fn pooling(&self, path: usize) -> &[bool] {
        [&self.und, &self.gen, &self.act][path]
    }

    /// The tokens a route of `module` is pooled over (paper masks; the state projection's
    /// one token per sample).
    pub fn pooled_tokens(&self, module: ModulePath) -> Vec<bool> {
        match module.triplet() {
            Some((_, path)) => self.pooling(path.index()).to_vec(),
            None => vec![true; self.batch],
        }
    }

    fn load_balance(&self, path: Option<usize>) -> Vec<bool> {
        match path {
            Some(0) => self.und.clone(),
            Some(1) => self.gen.clone(),
            Some(_) => self.act_all.clone(),
            // the state projection: one always-valid token per sample
            None => vec![true; self.batch],
        }
    }
}

/// Mean of `probs: (B, T, E)` over the masked tokens of each sample → `(B, E)`, and
/// whether each sample had any masked-in token.
pub fn pool(probs: Tensor<3>, mask: &[bool]) -> (Tensor<2>, Vec<bool>) {
    let [b, t, e] = probs.dims();
    assert_eq!(mask.len(), b * t, "one mask entry per token");
    let device = probs.device();
    let weights: Vec<f32> = mask.iter().map(|m| if *m { 1.0 } else { 0.0 }).collect();
    let counts: Vec<f32> = weights.chunks(t).map(|c| c.iter().sum()).collect();
    let valid = counts.iter().map(|c| *c > 0.0).collect();
    let norm: Vec<f32> =
        weights.chunks(t).zip(&counts).flat_map(|(c, n)| c.iter().map(move |w| w / n.max(1.0))).collect();
    let norm = Tensor::<3>::from_data(TensorData::new(norm, [b, t, 1]), &device);
    ((probs * norm).sum_dim(1).reshape([b, e]), valid)
}

/// One path's pooled `(B, E)` distribution and its per-sample validity.
type Pooled = (Tensor<2>, Vec<bool>);

/// What the MoSAIC objective needs from one forward's route records.
pub struct RoutingSummary {
    /// Pooled `q^U, q^G, q^A` of every triplet whose three modules carry routers.
    pub triplets: BTreeMap<String, TripletRoutes>,
    /// `L_aux`, the mean of the module-level load-balancing losses.
    pub load_balance: Tensor<1>,
}

/// The load-balancing loss of every recorded route of one forward and, when
/// `pool_triplets` (FARD or PCEA needs them), the pooled triplets (see the module doc
/// for the masks). Without it `triplets` is empty and no pooling runs.
pub fn summarize(
    routes: &[RouteRecord],
    masks: &PoolingMasks,
    top_k: usize,
    pool_triplets: bool,
) -> RoutingSummary {
    let mut one = summarize_shards(&[(routes, masks)], top_k, pool_triplets);
    one.pop().expect("one summary per shard")
}

/// [`summarize`] for a batch in shards (`shards[k]`: the route records of shard `k`'s
/// forward and its masks; every shard's forward went through the same modules). Each
/// shard's `load_balance` is its share of the whole batch's `L_aux` (the experts'
/// assignment shares come from all shards together), so the shares add up to the whole
/// batch's loss; its triplets are its own samples'.
pub fn summarize_shards(
    shards: &[(&[RouteRecord], &PoolingMasks)],
    top_k: usize,
    pool_triplets: bool,
) -> Vec<RoutingSummary> {
    let valid = |r: &RouteRecord, masks: &PoolingMasks| {
        masks.load_balance(r.module.triplet().map(|(_, path)| path.index()))
    };
    let records = shards.iter().map(|(routes, _)| routes.len()).min().unwrap_or(0);
    let whole: Vec<Assignments> = (0..records)
        .map(|i| {
            let parts: Vec<Assignments> = shards
                .iter()
                .map(|(routes, masks)| Assignments::of(&routes[i].probs, &valid(&routes[i], masks), top_k))
                .collect();
            Assignments::sum(&parts).expect("at least one shard")
        })
        .collect();
    shards
        .iter()
        .map(|(routes, masks)| {
            let mut parts: BTreeMap<String, [Option<Pooled>; 3]> = BTreeMap::new();
            let mut balance = Vec::new();
            let mut device = None;
            for (r, whole) in routes.iter().zip(&whole) {
                device.get_or_insert_with(|| r.probs.device());
                balance.push(load_balance::load_balance_share(
                    r.probs.clone(),
                    &valid(r, masks),
                    whole,
                    top_k,
                ));
                if let Some((name, path)) = r.module.triplet().filter(|_| pool_triplets) {
                    let path = path.index();
                    let pooled = pool(r.probs.clone(), masks.pooling(path));
                    parts.entry(name).or_default()[path] = Some(pooled);
                }
            }
            let device = device.unwrap_or_default();
            let mut triplets = BTreeMap::new();
            for (name, [u, g, a]) in parts {
                if let (Some((und, vu)), Some((gen, vg)), Some((act, va))) = (u, g, a) {
                    let valid = vu.iter().zip(&vg).zip(&va).map(|((x, y), z)| *x && *y && *z).collect();
                    triplets.insert(name, TripletRoutes { und, gen, act, valid });
                }
            }
            RoutingSummary { triplets, load_balance: load_balance::load_balance_loss(balance, &device) }
        })
        .collect()
}

/// Entropy of one token's dense router distribution over its `E` experts, divided by
/// `ln E`: 1 when the router is indifferent (uniform), 0 when it names one expert. The
/// common scale of the routing evidence written during training and by `robofl probe`,
/// so that numbers from either compare across `E`.
pub fn normalized_entropy(probs: impl IntoIterator<Item = f64>) -> f64 {
    let (mut entropy, mut experts) = (0.0, 0usize);
    for p in probs {
        if p > 0.0 {
            entropy -= p * p.ln();
        }
        experts += 1;
    }
    entropy / (experts as f64).ln().max(f64::MIN_POSITIVE)
}

#[cfg(test)]
mod tests {
    use super::normalized_entropy;

    #[test]
    fn normalized_entropy_is_one_for_uniform_and_zero_for_one_expert() {
        assert!((normalized_entropy([0.25; 4]) - 1.0).abs() < 1e-12);
        assert_eq!(normalized_entropy([0.0, 1.0, 0.0]), 0.0);
        // (0.5, 0.5, 0, 0): ln 2 / ln 4 = 1/2, whatever zeros are present.
        assert!((normalized_entropy([0.5, 0.5, 0.0, 0.0]) - 0.5).abs() < 1e-12);
        // One expert: ln 1 = 0 would divide by zero; the entropy is 0 and so is the result.
        assert_eq!(normalized_entropy([1.0]), 0.0);
        assert_eq!(normalized_entropy(std::iter::empty()), 0.0);
    }
}
