//! Both cores for one training step: data parallelism over shards of the batch.
//!
//! The batch's frames split into contiguous shards. Each shard's forward and backward run
//! on a rayon worker, on its own copy of the model's parameters: fresh autodiff leaves
//! with the same parameter ids, so the engine records one graph per shard and runs the
//! shards' backward passes concurrently (parameters shared between graphs would merge
//! them into one graph under one lock). The shards' gradients are then summed in shard
//! order, and the optimizer steps once.
//!
//! The sum is the whole batch's gradient up to float rounding: every shard's losses are
//! divided by the whole batch's valid-entry counts ([`WorldActionModel::loss_on`]), and
//! its flow times and noise are its rows of the whole batch's draws. Only dropout differs
//! from one forward over the whole batch: shard `k` draws its masks from stream `k` of
//! the step's seed. The shard count, never the thread count, fixes the numbers: the same
//! config and seed give the same result on one core or on sixteen.
//!
//! Sampling splits the same way ([`sample_actions`]): each sample's chunk depends only on
//! its own observation and noise, so the shards' chunks, stacked, are one call's chunk.
//!
//! An objective's extra terms are split the same way ([`crate::trainer::Objective`]):
//! MoSAIC's load balance takes the experts' assignment shares of the whole batch and each
//! shard's probabilities over the whole batch's token count; FARD divides each shard's
//! per-sample terms by the whole batch's valid samples.

use std::collections::BTreeMap;
use std::ops::Range;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rayon::prelude::*;
use robofl_adapters::{ExpertMixing, ForwardContext};
use robofl_data::TrainingFrame;

use crate::batch::{Batcher, ObservationBatch, TrainingBatch};
use crate::model::{FlowDraws, Losses, WorldActionModel};
use crate::optim::replace_leaf;
use crate::trainer::Objective;

/// Two shards: both cores of the machine this was tuned on. With the `cuda` feature one:
/// the GPU is one device, and shards would only split its launches (not measured).
pub const DEFAULT_SHARDS: usize = if cfg!(feature = "cuda") { 1 } else { 2 };

/// One step's batch, prepared shard by shard (the shards in parallel).
pub struct ShardedBatch {
    pub shards: Vec<TrainingBatch>,
    /// Each shard's samples within the whole batch.
    pub ranges: Vec<Range<usize>>,
}

/// `n` samples in `shards` contiguous near-equal parts (the first `n mod shards` parts one
/// sample longer); never an empty part.
pub fn shard_ranges(n: usize, shards: usize) -> Vec<Range<usize>> {
    let shards = shards.clamp(1, n.max(1));
    let (base, extra) = (n / shards, n % shards);
    let mut start = 0;
    (0..shards)
        .map(|k| {
            let len = base + usize::from(k < extra);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

impl ShardedBatch {
    pub fn new(batcher: &Batcher, frames: &[&TrainingFrame], shards: usize, device: &Device) -> Self {
        let ranges = shard_ranges(frames.len(), shards);
        let shards: Vec<TrainingBatch> =
            ranges.par_iter().map(|r| batcher.training(&frames[r.clone()], device)).collect();
        ShardedBatch { shards, ranges }
    }

    /// The whole batch's valid action entries and valid future-latent entries.
    pub fn valid_counts(&self) -> (usize, usize) {
        let actions = self.shards.iter().map(|s| s.valid_actions).sum();
        (actions, self.shards.iter().map(|s| s.valid_future).sum())
    }

    pub fn samples(&self) -> usize {
        self.ranges.last().map_or(0, |r| r.end)
    }
}

/// The whole batch's loss values, summed over the shards.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShardedLosses {
    pub total: f64,
    pub action: f64,
    pub gen: f64,
}

/// One step after its forward passes: the whole batch's loss values and extra terms, and
/// each shard's graph, waiting for [`ShardedStep::backward`].
pub struct ShardedStep {
    pub losses: ShardedLosses,
    /// The objective's extra terms of the whole batch, unweighted (empty for none).
    pub terms: BTreeMap<String, f64>,
    graphs: Vec<(WorldActionModel, Tensor<1>)>,
}

/// The forward passes of one training step: `L_action + λ_gen L_gen` plus `objective`'s
/// extra terms on every shard of `batch`, in parallel. `draws` are the whole batch's
/// flow draws; shard `k`'s dropout (and expert sampling, under `mixing`) comes from
/// stream `k` of `dropout_seed`. One shard runs on the calling thread on `model`'s own
/// parameters.
pub fn forward(
    model: &WorldActionModel,
    batch: &ShardedBatch,
    draws: &FlowDraws,
    dropout_seed: u64,
    mixing: ExpertMixing,
    objective: &mut dyn Objective,
) -> ShardedStep {
    let whole = batch.valid_counts();
    let run = |k: usize, local: WorldActionModel| {
        let mut ctx = ForwardContext::train_shard(dropout_seed, k as u64);
        ctx.mixing = mixing;
        let range = batch.ranges[k].clone();
        let losses = local.loss_on(&batch.shards[k], &draws.rows(range), Some(whole), &mut ctx);
        (local, losses, ctx)
    };
    let passes: Vec<(WorldActionModel, Losses, ForwardContext)> = if batch.shards.len() == 1 {
        vec![run(0, model.clone())]
    } else {
        (0..batch.shards.len()).into_par_iter().map(|k| run(k, fresh_leaves(model.clone()))).collect()
    };
    let mut losses = ShardedLosses { total: 0.0, action: 0.0, gen: 0.0 };
    for (_, l, _) in &passes {
        losses.action += l.action.clone().into_scalar::<f32>() as f64;
        losses.gen += l.gen.clone().into_scalar::<f32>() as f64;
    }
    let views: Vec<(&TrainingBatch, &ForwardContext)> =
        batch.shards.iter().zip(&passes).map(|(b, (_, _, ctx))| (b, ctx)).collect();
    let (shares, terms) = objective.extra(&views).map_or_else(Default::default, |e| (e.weighted, e.terms));
    let mut shares = shares.into_iter();
    let mut graphs = Vec::with_capacity(passes.len());
    for (local, l, _) in passes {
        let total = match shares.next() {
            Some(share) => l.total + share,
            None => l.total,
        };
        losses.total += total.clone().into_scalar::<f32>() as f64;
        graphs.push((local, total));
    }
    ShardedStep { losses, terms, graphs }
}

impl ShardedStep {
    /// The backward passes, in parallel; the shards' gradients summed per parameter of
    /// `model`, in shard order.
    pub fn backward(self, model: &WorldActionModel) -> GradientsParams {
        let grads: Vec<GradientsParams> = self
            .graphs
            .into_par_iter()
            .map(|(local, total)| GradientsParams::from_grads(total.backward(), &local))
            .collect();
        sum_gradients(model, grads)
    }
}

/// `module` with every parameter a new autodiff leaf of the same value, id and gradient
/// requirement. (`Module::fork` would record a device move on each original leaf: graphs
/// that no backward ever consumes, which the engine's sweep then walks at every step.)
fn fresh_leaves<M: Module>(module: M) -> M {
    new_leaves(module, true)
}

/// `module` with every parameter a new leaf of the same value and id that requires no
/// gradient: forwards on it record no graph (evaluations inside a training step, such as
/// router assignment's forced-expert losses, on a worker thread each).
pub fn untracked<M: Module>(module: M) -> M {
    new_leaves(module, false)
}

/// Every parameter of `module` a new leaf of the same value and id, keeping its gradient
/// requirement when `keep_grad`, else requiring none.
fn new_leaves<M: Module>(module: M, keep_grad: bool) -> M {
    struct NewLeaves {
        keep_grad: bool,
    }
    impl ModuleMapper for NewLeaves {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, tensor, mapper) = param.consume();
            let value = if self.keep_grad {
                replace_leaf(tensor, |value| value)
            } else if tensor.is_autodiff() {
                Tensor::from_inner(tensor.inner())
            } else {
                tensor
            };
            Param::from_mapped_value(id, value, mapper)
        }
    }
    module.map(&mut NewLeaves { keep_grad })
}

/// Per parameter of `module`, the sum of its gradients in `parts`, added in order.
pub fn sum_gradients<M: Module>(module: &M, parts: Vec<GradientsParams>) -> GradientsParams {
    struct Summer {
        parts: Vec<GradientsParams>,
        out: GradientsParams,
    }
    impl ModuleVisitor for Summer {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let sum = self.parts.iter_mut().filter_map(|g| g.remove::<D>(param.id)).reduce(|a, b| a + b);
            if let Some(sum) = sum {
                self.out.register::<D>(param.id, sum);
            }
        }
    }
    let mut summer = Summer { parts, out: GradientsParams::new() };
    module.visit(&mut summer);
    summer.out
}

/// [`WorldActionModel::sample_actions`] (prefix once, then the Euler steps) on `shards`
/// shards of the batch in parallel, the chunks stacked in order. `x1`: `(B, H, A)`.
pub fn sample_actions(
    model: &WorldActionModel,
    obs: &ObservationBatch,
    x1: Tensor<3>,
    shards: usize,
) -> Tensor<3> {
    let ranges = shard_ranges(obs.batch, shards);
    if ranges.len() == 1 {
        return model.sample_actions(obs, x1, &mut ForwardContext::eval());
    }
    let chunks: Vec<Tensor<3>> = ranges
        .into_par_iter()
        .map(|r| {
            let noise = x1.clone().narrow(0, r.start, r.len());
            model.sample_actions(&obs.rows(r), noise, &mut ForwardContext::eval())
        })
        .collect();
    Tensor::cat(chunks, 0)
}

/// Every gradient of `module`'s parameters present in `grads`, as host values, in the
/// module's visiting order: what checks of one gradient against another compare.
pub fn host_gradients<M: Module>(module: &M, grads: &GradientsParams) -> Vec<Vec<f32>> {
    struct Collect<'a> {
        grads: &'a GradientsParams,
        out: Vec<Vec<f32>>,
    }
    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.out.push(g.into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default());
            }
        }
    }
    let mut collect = Collect { grads, out: Vec::new() };
    module.visit(&mut collect);
    collect.out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_ranges_cover_the_batch_in_near_equal_contiguous_parts() {
        assert_eq!(shard_ranges(32, 2), vec![0..16, 16..32]);
        assert_eq!(shard_ranges(7, 3), vec![0..3, 3..5, 5..7]);
        assert_eq!(shard_ranges(3, 8), vec![0..1, 1..2, 2..3]);
        assert_eq!(shard_ranges(5, 0), vec![0..5]);
        assert_eq!(shard_ranges(0, 2), vec![0..0]);
    }
}
