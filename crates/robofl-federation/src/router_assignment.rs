//! Router assignment (a study of docs/results/routing.md, **outside the paper**, which
//! trains its routers by the routed action loss alone): for the first steps of the
//! server's router warm-up, each router learns to predict, for every sample, the sample's
//! **best single expert** — the slot that, serving every expert bank of the model alone,
//! gives the sample the lowest action loss under the step's own flow draws.
//!
//! This borrows the hard-assignment (hard EM) way of training a mixture's gate: the routed
//! loss's gradient moves a router along the simplex from where it stands and settles in
//! whatever blend of experts serves the tokens locally best, while the assignment compares
//! the experts at the simplex's corners, one at a time, and sends each sample towards the
//! corner that explains it. It reads no owner or family label: only the server's own
//! frames and the experts installed in its slots.
//!
//! The term, per step: `L_assign = mean_banks [ Σ_tokens −m_b ln p_{e*(b)}(z) / Σ_tokens m_b ]`
//! over each bank's pooled tokens (the paper's masks: valid understanding and generation
//! tokens, the action tokens without the state token, the state projection's one token),
//! where `p` is the router's dense distribution, `e*(b)` the best single expert of the
//! token's sample `b` and `m_b = 1 − L_best / L_next` its relative margin over the next
//! best slot: a sample on which two experts tie (high flow noise, a phase every expert
//! serves alike) carries no evidence of which expert explains it and pulls its router
//! nowhere, instead of towards an even spread. The term joins the server's routed
//! objective in these steps (`L_action + λ_gen L_gen + λ_aux L_aux + … + λ_assign L_assign`,
//! `λ_assign` = `mosaic.router_assignment_weight`, 1 by default; the logged `assignment`
//! is `L_assign` itself): the
//! assignment tells each router which corner explains a sample, and the routed loss how
//! sharply to take it — alone, the assignment leaves soft routers whose blend fits the
//! objective worse (docs/results/routing.md).

use std::collections::BTreeMap;

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;
use robofl_adapters::{ForwardContext, InterventionScope, RouteIntervention};
use robofl_model::batch::TrainingBatch;
use robofl_model::data_parallel::{untracked, ShardedBatch};
use robofl_model::model::FlowDraws;
use robofl_model::routing::PoolingMasks;
use robofl_model::trainer::{ExtraLoss, Objective};
use robofl_model::WorldActionModel;

use crate::objective::scalar_sum;

/// Each sample's best single expert of `batch` under `draws` (its whole-batch draws), shard
/// by shard in parallel: the slot among `experts` whose forward with every bank on that
/// slot alone gives the sample the lowest action loss (the lowest slot on a tie; a
/// non-finite loss never wins), with its relative margin `1 − L_best / L_next` over the
/// next best slot (0 on a tie, where the sample says nothing about which expert explains
/// it; 1 for a single slot).
pub fn best_single_experts(
    model: &WorldActionModel,
    batch: &ShardedBatch,
    draws: &FlowDraws,
    experts: usize,
) -> Vec<Vec<(usize, f32)>> {
    (0..batch.shards.len())
        .into_par_iter()
        .map(|k| {
            let local = untracked(model.clone());
            let shard = &batch.shards[k];
            let rows = draws.rows(batch.ranges[k].clone());
            let losses: Vec<Vec<f32>> = (0..experts)
                .map(|e| {
                    let mut ctx = ForwardContext::eval();
                    ctx.intervention = Some((InterventionScope::Every, RouteIntervention::Expert(e)));
                    local.sample_action_losses(shard, &rows, &mut ctx)
                })
                .collect();
            (0..batch.ranges[k].len())
                .map(|b| best_with_margin(&losses.iter().map(|l| l.get(b).copied()).collect::<Vec<_>>()))
                .collect()
        })
        .collect()
}

/// The index of the smallest finite value (the first on a tie; 0 when none is finite) and
/// its relative margin `1 − best / next` over the smallest finite value at another index
/// (0 on a tie or without another finite value; 1 when there is a single value).
fn best_with_margin(values: &[Option<f32>]) -> (usize, f32) {
    let mut best: Option<(usize, f32)> = None;
    let mut next = f32::INFINITY;
    for (index, v) in
        values.iter().enumerate().filter_map(|(i, v)| v.filter(|v| v.is_finite()).map(|v| (i, v)))
    {
        match best {
            Some((_, b)) if v >= b => next = next.min(v),
            _ => {
                if let Some((_, b)) = best {
                    next = next.min(b);
                }
                best = Some((index, v));
            }
        }
    }
    match best {
        Some((index, l)) if next.is_finite() && next > 0.0 => (index, (1.0 - l / next).clamp(0.0, 1.0)),
        Some((index, _)) if values.len() == 1 => (index, 1.0),
        Some((index, _)) => (index, 0.0),
        None => (0, 0.0),
    }
}

/// The router-assignment objective of a run of steps: the objective it adds its term to
/// (the server's routed objective), the targets of the step about to run (set by
/// [`Objective::prepare`]) and the cross-entropy of every router towards them.
pub struct RouterAssignment<'a> {
    /// E, the expert slots.
    pub experts: usize,
    /// H, the action chunk (the A segment is the state token plus H actions).
    pub chunk: usize,
    /// λ_assign, the term's weight against the objective it joins.
    pub weight: f32,
    /// The objective whose terms the assignment term joins.
    routed: &'a mut dyn Objective,
    /// Per shard of the current step, each sample's best single expert and its margin.
    targets: Vec<Vec<(usize, f32)>>,
    /// Over the steps run: how many samples each slot was the best single expert of.
    pub target_counts: Vec<usize>,
}

impl<'a> RouterAssignment<'a> {
    pub fn new(experts: usize, chunk: usize, weight: f32, routed: &'a mut dyn Objective) -> Self {
        RouterAssignment {
            experts,
            chunk,
            weight,
            routed,
            targets: Vec::new(),
            target_counts: vec![0; experts],
        }
    }

    /// `L_assign` of the step's shards: one share per shard and the whole batch's value.
    fn assignment_term(&self, shards: &[(&TrainingBatch, &ForwardContext)]) -> Option<(Vec<Tensor<1>>, f64)> {
        let records = shards.iter().map(|(_, ctx)| ctx.routes.len()).min().unwrap_or(0);
        if records == 0 || self.targets.len() != shards.len() {
            return None;
        }
        // Per shard and record, each token's weight at its sample's target slot; per record,
        // their sum over the whole batch, by which every shard's share divides.
        let picks: Vec<Vec<Vec<f32>>> = shards
            .iter()
            .zip(&self.targets)
            .map(|((batch, ctx), targets)| {
                let masks = PoolingMasks::new(&batch.obs, self.chunk);
                ctx.routes
                    .iter()
                    .take(records)
                    .map(|r| {
                        let [b, n, e] = r.probs.dims();
                        assignment_weights(targets, &masks.pooled_tokens(r.module), [b, n, e])
                    })
                    .collect()
            })
            .collect();
        let totals: Vec<f32> =
            (0..records).map(|r| picks.iter().map(|shard| shard[r].iter().sum::<f32>()).sum()).collect();
        let weighted: Vec<Tensor<1>> = shards
            .iter()
            .zip(picks)
            .map(|((_, ctx), shard_picks)| {
                let device = ctx.routes[0].probs.device();
                let mut share = Tensor::<1>::zeros([1], &device);
                for ((record, picks), total) in ctx.routes.iter().zip(shard_picks).zip(&totals) {
                    let picks = Tensor::<3>::from_data(TensorData::new(picks, record.probs.dims()), &device);
                    let log_p = record.probs.clone().clamp_min(1e-12).log();
                    let nll = (log_p * picks).sum().neg();
                    share = share + nll.div_scalar(total.max(1e-6) * records as f32);
                }
                share
            })
            .collect();
        let value = scalar_sum(&weighted);
        Some((weighted, value))
    }
}

impl Objective for RouterAssignment<'_> {
    fn prepare(&mut self, model: &WorldActionModel, batch: &ShardedBatch, draws: &FlowDraws) {
        self.routed.prepare(model, batch, draws);
        self.targets = best_single_experts(model, batch, draws, self.experts);
        for &(e, _) in self.targets.iter().flatten() {
            if let Some(count) = self.target_counts.get_mut(e) {
                *count += 1;
            }
        }
    }

    fn extra(&mut self, shards: &[(&TrainingBatch, &ForwardContext)]) -> Option<ExtraLoss> {
        let routed = self.routed.extra(shards);
        let Some((shares, value)) = self.assignment_term(shards) else { return routed };
        let ExtraLoss { weighted, mut terms } =
            routed.unwrap_or_else(|| ExtraLoss { weighted: Vec::new(), terms: BTreeMap::new() });
        let shares = shares.into_iter().map(|a| a.mul_scalar(self.weight));
        let weighted = if weighted.is_empty() {
            shares.collect()
        } else {
            weighted.into_iter().zip(shares).map(|(w, a)| w + a).collect()
        };
        terms.insert("assignment".to_string(), value);
        Some(ExtraLoss { weighted, terms })
    }
}

/// `(b, n, e)` row-major: each pooled token's sample's weight at its target slot, else 0.
fn assignment_weights(targets: &[(usize, f32)], pooled: &[bool], [b, n, e]: [usize; 3]) -> Vec<f32> {
    let mut out = vec![0.0f32; b * n * e];
    for sample in 0..b {
        let Some(&(target, weight)) = targets.get(sample).filter(|(t, _)| *t < e) else { continue };
        for token in 0..n {
            if pooled.get(sample * n + token).copied().unwrap_or(false) {
                out[(sample * n + token) * e + target] = weight;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_with_margin_takes_the_first_smallest_finite_value() {
        assert_eq!(best_with_margin(&[Some(0.5), Some(0.2), Some(0.2)]), (1, 0.0));
        assert_eq!(best_with_margin(&[Some(f32::NAN), Some(0.9), Some(f32::INFINITY)]).0, 1);
        assert_eq!(best_with_margin(&[None, Some(f32::NAN)]).0, 0);
        // 1 − 0.2 / 0.8, the next best after a larger first value.
        let (best, margin) = best_with_margin(&[Some(0.8), Some(0.2), Some(1.0)]);
        assert_eq!(best, 1);
        assert!((margin - 0.75).abs() < 1e-6, "{margin}");
        assert_eq!(best_with_margin(&[Some(0.3)]), (0, 1.0));
        assert_eq!(best_with_margin(&[Some(0.3), None]), (0, 0.0));
    }

    #[test]
    fn assignment_weights_mark_each_pooled_token_at_its_samples_target() {
        // Two samples of two tokens, three slots; sample 0 → slot 2, sample 1 → slot 0;
        // sample 1's second token is not pooled.
        let w = assignment_weights(&[(2, 1.0), (0, 0.5)], &[true, true, true, false], [2, 2, 3]);
        assert_eq!(w, vec![0., 0., 1., 0., 0., 1., 0.5, 0., 0., 0., 0., 0.]);
    }
}
