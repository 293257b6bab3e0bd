//! The routed training objective of the MoSAIC server (paper, Method §FARD):
//!
//! `L_MoSAIC = L_action + λ_gen L_gen + λ_aux L_aux + λ_FARD^(τ) L_FARD`,
//!
//! plus, while it trains, the detached PCEA evidence of every valid sample. FedMoE
//! clients and server use the same objective without FARD and evidence.

use std::collections::BTreeMap;

use burn::tensor::Tensor;
use robofl_adapters::fard::fard_loss_share;
use robofl_adapters::pcea::Evidence;
use robofl_adapters::{ForwardContext, ModulePath, RouteRecord};
use robofl_model::batch::TrainingBatch;
use robofl_model::routing::{normalized_entropy, summarize_shards, PoolingMasks};
use robofl_model::trainer::{ExtraLoss, Objective};

pub struct RoutedObjective {
    /// λ_aux.
    pub lambda_aux: f32,
    /// λ_FARD^(τ) of this round; 0 turns FARD off.
    pub lambda_fard: f32,
    pub top_k: usize,
    /// H, the action chunk (the A segment is the state token plus H actions).
    pub chunk: usize,
    /// Collected when present (PCEA).
    pub evidence: Option<Evidence>,
    /// Sum over steps of each expert's activation frequency (the share of routed tokens
    /// that used it), and the step count: the clients' expert-usage report, which weights
    /// the FedVLA-style expert-driven aggregation.
    pub usage: Option<(Vec<f64>, usize)>,
    /// Collected when present: routing entropy and expert usage per expert bank.
    pub routing: Option<RoutingStats>,
}

/// How the routers spread tokens over the experts while the server trained: per layer and
/// path (`layers.3.act`, the mean over that path's expert banks in the layer), the mean
/// dense probability of each expert over the routed tokens (usage) and the mean entropy of
/// each token's dense distribution, divided by ln E (1: uniform, 0: one expert). Evidence
/// for reading results: collapsed routing (entropy near 0, one expert's usage near 1) or
/// indifferent routing (entropy near 1, flat usage) both say the experts are not being
/// chosen by input.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RoutingStats {
    groups: BTreeMap<String, (Vec<f64>, f64, usize)>,
}

impl RoutingStats {
    /// Add one module's dense probabilities `(tokens, E)`.
    pub fn add(&mut self, module: ModulePath, probs: &[Vec<f64>]) {
        let Some(e) = probs.first().map(Vec::len) else { return };
        let n = probs.len() as f64;
        let mut usage = vec![0.0; e];
        let mut entropy = 0.0;
        for p in probs {
            for (u, v) in usage.iter_mut().zip(p) {
                *u += v / n;
            }
            entropy += normalized_entropy(p.iter().copied()) / n;
        }
        let g = self.groups.entry(module.routing_group()).or_insert_with(|| (vec![0.0; e], 0.0, 0));
        for (a, u) in g.0.iter_mut().zip(usage) {
            *a += u;
        }
        g.1 += entropy;
        g.2 += 1;
    }

    /// Per group: (mean usage per expert, mean normalized entropy).
    pub fn summary(&self) -> BTreeMap<String, (Vec<f64>, f64)> {
        self.groups
            .iter()
            .map(|(k, (u, h, n))| {
                let n = (*n).max(1) as f64;
                (k.clone(), (u.iter().map(|v| v / n).collect(), h / n))
            })
            .collect()
    }
}

fn host_rows(t: &Tensor<2>) -> Vec<Vec<f64>> {
    let [_, e] = t.dims();
    let v: Vec<f32> =
        t.clone().detach().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 probabilities");
    v.chunks(e).map(|r| r.iter().map(|x| *x as f64).collect()).collect()
}

impl Objective for RoutedObjective {
    fn extra(&mut self, shards: &[(&TrainingBatch, &ForwardContext)]) -> Option<ExtraLoss> {
        if shards.is_empty() || shards.iter().any(|(_, ctx)| ctx.routes.is_empty()) {
            return None;
        }
        let masks: Vec<PoolingMasks> =
            shards.iter().map(|(b, _)| PoolingMasks::new(&b.obs, self.chunk)).collect();
        let pool_triplets = self.lambda_fard > 0.0 || self.evidence.is_some();
        let views: Vec<(&[RouteRecord], &PoolingMasks)> =
            shards.iter().zip(&masks).map(|((_, ctx), m)| (ctx.routes.as_slice(), m)).collect();
        let summaries = summarize_shards(&views, self.top_k, pool_triplets);
        let mut terms = BTreeMap::new();
        let aux: Vec<Tensor<1>> = summaries.iter().map(|s| s.load_balance.clone()).collect();
        terms.insert("aux".to_string(), scalar_sum(&aux));
        let mut weighted: Vec<Tensor<1>> = aux.into_iter().map(|a| a.mul_scalar(self.lambda_aux)).collect();
        if self.lambda_fard > 0.0 {
            // Whole-batch valid samples per triplet, over every shard that pooled it.
            let mut totals: BTreeMap<&String, usize> = BTreeMap::new();
            for (name, t) in summaries.iter().flat_map(|s| &s.triplets) {
                *totals.entry(name).or_default() += t.valid_samples();
            }
            let counted = totals.values().filter(|n| **n > 0).count();
            let fard: Vec<Tensor<1>> = summaries
                .iter()
                .zip(shards)
                .map(|(s, (b, _))| {
                    let triplets: Vec<_> = s.triplets.iter().map(|(name, t)| (t, totals[name])).collect();
                    fard_loss_share(&triplets, counted, &b.actions.device())
                })
                .collect();
            terms.insert("fard".to_string(), scalar_sum(&fard));
            for (w, f) in weighted.iter_mut().zip(fard) {
                *w = w.clone() + f.mul_scalar(self.lambda_fard);
            }
        }
        if let Some(evidence) = &mut self.evidence {
            for summary in &summaries {
                for (name, t) in &summary.triplets {
                    let (u, g, a) = (host_rows(&t.und), host_rows(&t.gen), host_rows(&t.act));
                    for (b, valid) in t.valid.iter().enumerate() {
                        if *valid {
                            evidence.add(name, &u[b], &g[b], &a[b]);
                        }
                    }
                }
            }
        }
        // Per route record, the whole batch's token rows (the shards' rows in order).
        let records = shards.iter().map(|(_, ctx)| ctx.routes.len()).min().unwrap_or(0);
        let whole_rows = |of: fn(&RouteRecord) -> &Tensor<3>| -> Vec<(ModulePath, Vec<Vec<f64>>)> {
            (0..records)
                .map(|i| {
                    let module = shards[0].1.routes[i].module;
                    let rows = shards
                        .iter()
                        .flat_map(|(_, ctx)| {
                            let t = of(&ctx.routes[i]);
                            let [b, n, e] = t.dims();
                            host_rows(&t.clone().reshape([b * n, e]))
                        })
                        .collect();
                    (module, rows)
                })
                .collect()
        };
        if let Some(stats) = &mut self.routing {
            for (module, rows) in whole_rows(|r| &r.probs) {
                stats.add(module, &rows);
            }
        }
        if let Some((sums, steps)) = &mut self.usage {
            let records = whole_rows(|r| &r.active);
            let mut per_expert = vec![0.0; sums.len()];
            for (_, rows) in &records {
                let n = rows.len().max(1) as f64;
                for row in rows {
                    for (acc, v) in per_expert.iter_mut().zip(row) {
                        *acc += v / n;
                    }
                }
            }
            for (s, v) in sums.iter_mut().zip(per_expert) {
                *s += v / records.len().max(1) as f64;
            }
            *steps += 1;
        }
        Some(ExtraLoss { weighted, terms })
    }
}

/// The sum of one-element tensors, on the host.
pub(crate) fn scalar_sum(parts: &[Tensor<1>]) -> f64 {
    parts.iter().map(|t| t.clone().into_scalar::<f32>() as f64).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn routing_stats_average_usage_and_normalized_entropy_per_layer_and_path() {
        let mut stats = RoutingStats::default();
        // Two banks of layer 0's action path: one token uniform (entropy 1), one token on
        // one expert (entropy 0); then a second bank with the same two tokens swapped.
        stats.add("layers.0.act.mlp.up_proj".parse().unwrap(), &[vec![0.5, 0.5], vec![1.0, 0.0]]);
        stats.add("layers.0.act.mlp.down_proj".parse().unwrap(), &[vec![0.0, 1.0], vec![0.5, 0.5]]);
        stats.add("layers.1.und.self_attn.q_proj".parse().unwrap(), &[vec![0.25, 0.75]]);
        let s = stats.summary();
        let (usage, entropy) = &s["layers.0.act"];
        // usage: bank 1 (0.75, 0.25), bank 2 (0.25, 0.75) → (0.5, 0.5); entropy 0.5 each.
        assert!((usage[0] - 0.5).abs() < 1e-12 && (usage[1] - 0.5).abs() < 1e-12, "{usage:?}");
        assert!((entropy - 0.5).abs() < 1e-12, "{entropy}");
        // H(0.25, 0.75) / ln 2 = 0.8112781244591328 (by hand: −(¼ ln ¼ + ¾ ln ¾) / ln 2).
        assert!((s["layers.1.und"].1 - 0.8112781244591328).abs() < 1e-12);
    }
}
