//! The training loop shared by pretraining, centralized LoRA and (later) federated
//! clients: a shuffled frame-level loader (no task balancing, paper "Sampling and update
//! accounting"), `L_action + λ_gen L_gen`, global-norm clipping and AdamW.

use std::collections::BTreeMap;
use std::sync::Arc;

use burn::tensor::Tensor;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{ExpertMixing, ForwardContext};
use robofl_data::{frames::frame_index, Demonstration, FrameSpec, TrainingFrame};
use serde::{Deserialize, Serialize};

use crate::batch::{Batcher, TrainingBatch};
use crate::config::ConfigError;
use crate::data_parallel::{self, ShardedBatch, DEFAULT_SHARDS};
use crate::model::{FlowDraws, WorldActionModel};
use crate::optim::{AdamW, OptimConfig};

/// Training met a value that would make every later step meaningless; nothing is
/// written after it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("step {step}: {term} is {value} (not finite); training stopped")]
pub struct NonFinite {
    /// The optimizer step (1-based) at which it happened.
    pub step: usize,
    /// `loss` (the total), `action loss`, `generation loss`, an extra term's name,
    /// `gradient norm` or `learning rate`.
    pub term: String,
    pub value: f64,
}

/// Why a saved frame loader does not fit this loader.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LoaderStateError {
    #[error("the saved frame order covers {saved} frames, not this loader's {here} frames")]
    Frames { saved: usize, here: usize },
    #[error("cursor {cursor} is past the {frames} frames")]
    Cursor { cursor: usize, frames: usize },
    #[error("rng word position '{0}'")]
    WordPosition(String),
}

/// Cycles through a shuffled list of (demonstration, step) frames, reshuffling at the end
/// of each pass. The epoch setting repeats the step loop; it does not promise a full pass.
#[derive(Clone)]
pub struct FrameLoader {
    demos: Arc<[Demonstration]>,
    spec: FrameSpec,
    order: Vec<(usize, usize)>,
    cursor: usize,
    rng: ChaCha8Rng,
}

impl FrameLoader {
    pub fn new(demos: impl Into<Arc<[Demonstration]>>, spec: FrameSpec, seed: u64) -> Self {
        let demos = demos.into();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut order = frame_index(&demos);
        order.shuffle(&mut rng);
        FrameLoader { demos, spec, order, cursor: 0, rng }
    }

    pub fn frames(&self) -> usize {
        self.order.len()
    }

    /// Where the loader is in its shuffled pass: enough to continue bit-identically
    /// after a restart.
    pub fn state(&self) -> LoaderState {
        LoaderState {
            order: self.order.clone(),
            cursor: self.cursor,
            rng_seed: self.rng.get_seed(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
        }
    }

    /// Continue from `state`, which must describe this loader's demonstrations.
    pub fn restore(&mut self, state: &LoaderState) -> Result<(), LoaderStateError> {
        let mut expected = frame_index(&self.demos);
        let mut got = state.order.clone();
        expected.sort_unstable();
        got.sort_unstable();
        if expected != got {
            return Err(LoaderStateError::Frames { saved: state.order.len(), here: self.order.len() });
        }
        if state.cursor > state.order.len() {
            return Err(LoaderStateError::Cursor { cursor: state.cursor, frames: state.order.len() });
        }
        let word_pos: u128 = state
            .rng_word_pos
            .parse()
            .map_err(|_| LoaderStateError::WordPosition(state.rng_word_pos.clone()))?;
        let mut rng = ChaCha8Rng::from_seed(state.rng_seed);
        rng.set_stream(state.rng_stream);
        rng.set_word_pos(word_pos);
        self.order = state.order.clone();
        self.cursor = state.cursor;
        self.rng = rng;
        Ok(())
    }

    pub fn next_batch(&mut self, size: usize) -> Vec<TrainingFrame> {
        assert!(!self.order.is_empty(), "a frame loader without frames cannot make a batch");
        let mut out = Vec::with_capacity(size);
        while out.len() < size {
            if self.cursor == self.order.len() {
                self.order.shuffle(&mut self.rng);
                self.cursor = 0;
            }
            let (d, t) = self.order[self.cursor];
            self.cursor += 1;
            out.push(self.spec.frame(&self.demos[d], t));
        }
        out
    }
}

/// A [`FrameLoader`]'s position (the ChaCha word position is a decimal string: JSON
/// numbers cannot hold a u128).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoaderState {
    pub order: Vec<(usize, usize)>,
    pub cursor: usize,
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    pub rng_word_pos: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch_size: usize,
    pub seed: u64,
    /// Shards of each batch trained in parallel ([`crate::data_parallel`]); at most one
    /// per sample. The count, not the machine's cores, fixes the result.
    pub shards: usize,
    /// How the expert banks mix their experts in these steps.
    #[serde(default)]
    pub mixing: ExpertMixing,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig::new(1000, 32, 0)
    }
}

impl TrainConfig {
    /// `steps` steps of `batch_size` samples with the default sharding.
    pub fn new(steps: usize, batch_size: usize, seed: u64) -> Self {
        TrainConfig { steps, batch_size, seed, shards: DEFAULT_SHARDS, mixing: ExpertMixing::Routed }
    }
}

/// Metrics of one optimizer step.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub loss: f64,
    pub action_loss: f64,
    pub gen_loss: f64,
    pub grad_norm: f64,
    pub lr: f64,
    /// Extra objective terms by name (MoSAIC: `aux`, `fard`), unweighted.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub terms: BTreeMap<String, f64>,
}

/// Terms a training run adds to `L_action + λ_gen L_gen`, computed after the forward
/// passes from the batch and the router probabilities each forward recorded.
pub trait Objective {
    /// `shards[k]`: shard `k`'s batch and its forward's context (one shard when the
    /// batch ran in one graph). The weighted extra loss as one share per shard, on that
    /// shard's graph — the shares add up to what one forward over the whole batch would
    /// give — and the whole batch's unweighted terms for the log; `None` adds nothing.
    fn extra(&mut self, shards: &[(&TrainingBatch, &ForwardContext)]) -> Option<ExtraLoss>;

    /// Called before each step's forward passes with the model, the step's batch and its
    /// flow draws: for terms that need the model's own evaluations of the batch (router
    /// assignment's targets). Nothing by default.
    fn prepare(&mut self, _model: &WorldActionModel, _batch: &ShardedBatch, _draws: &FlowDraws) {}
}

pub struct ExtraLoss {
    /// One weighted share per shard.
    pub weighted: Vec<Tensor<1>>,
    pub terms: BTreeMap<String, f64>,
}

/// `L_action + λ_gen L_gen` alone (pretraining, LoRA clients, centralized LoRA).
pub struct FlowMatchingOnly;

impl Objective for FlowMatchingOnly {
    fn extra(&mut self, _: &[(&TrainingBatch, &ForwardContext)]) -> Option<ExtraLoss> {
        None
    }
}

/// Run `config.steps` optimizer steps. `model` must live on an autodiff device with its
/// trainable parameters marked (see [`WorldActionModel::with_scope`]). `on_step` sees
/// every step's metrics (progress bars, logs).
pub fn train(
    mut model: WorldActionModel,
    loader: &mut FrameLoader,
    batcher: &Batcher,
    optimizer: &mut AdamW,
    config: &TrainConfig,
    objective: &mut dyn Objective,
    mut on_step: impl FnMut(&StepLog),
) -> (WorldActionModel, Result<Vec<StepLog>, NonFinite>) {
    let device = model.und_token_embed.val().device();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x7247_a1e5);
    // Grown as steps run: a step count says how long to train, not what to reserve.
    let mut logs = Vec::new();
    let shards = config.shards.clamp(1, config.batch_size.max(1));
    for _ in 0..config.steps {
        let frames = loader.next_batch(config.batch_size);
        let refs: Vec<&TrainingFrame> = frames.iter().collect();
        let batch = ShardedBatch::new(batcher, &refs, shards, &device);
        let dropout_seed: u64 = rand::Rng::gen(&mut rng);
        let [_, h, a] = batch.shards[0].actions.dims();
        let draws = FlowDraws::draw(batch.samples(), h * a, &mut rng);
        objective.prepare(&model, &batch, &draws);
        let mut pending =
            data_parallel::forward(&model, &batch, &draws, dropout_seed, config.mixing, objective);
        let (losses, terms) = (pending.losses, std::mem::take(&mut pending.terms));
        let step = optimizer.step + 1;
        let checked =
            [("loss", losses.total), ("action loss", losses.action), ("generation loss", losses.gen)];
        let extra = terms.iter().map(|(k, v)| (k.as_str(), *v));
        // A non-finite loss stops before its backward.
        if let Some((term, value)) = checked.into_iter().chain(extra).find(|(_, v)| !v.is_finite()) {
            return (model, Err(NonFinite { step, term: term.to_string(), value }));
        }
        let grads = pending.backward(&model);
        let (next, report) = optimizer.step(model, grads);
        model = next;
        for (term, value) in [("gradient norm", report.grad_norm), ("learning rate", report.lr)] {
            if !value.is_finite() {
                return (model, Err(NonFinite { step, term: term.to_string(), value }));
            }
        }
        let log = StepLog {
            step: optimizer.step,
            loss: losses.total,
            action_loss: losses.action,
            gen_loss: losses.gen,
            grad_norm: report.grad_norm,
            lr: report.lr,
            terms,
        };
        on_step(&log);
        logs.push(log);
    }
    (model, Ok(logs))
}

/// Train `model` on `demos` under plain flow matching with a fresh optimizer: the whole
/// of pretraining and of centralized LoRA. Fails only if built-in-suite demonstrations
/// meet a model whose views the suite does not render.
pub fn fit(
    model: WorldActionModel,
    demos: impl Into<Arc<[Demonstration]>>,
    optim: OptimConfig,
    config: &TrainConfig,
    on_step: impl FnMut(&StepLog),
) -> Result<(WorldActionModel, AdamW, Vec<StepLog>), FitError> {
    let demos: Arc<[Demonstration]> = demos.into();
    let spec = model.config.frame_spec_for(&demos)?;
    let batcher = Batcher::new(&model.config, robofl_data::frames::action_width(&demos));
    let mut loader = FrameLoader::new(demos, spec, config.seed);
    let mut optimizer = AdamW::new(optim);
    let (model, logs) =
        train(model, &mut loader, &batcher, &mut optimizer, config, &mut FlowMatchingOnly, on_step);
    Ok((model, optimizer, logs?))
}

#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    NonFinite(#[from] NonFinite),
}
