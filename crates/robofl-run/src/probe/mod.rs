//! What a run's server MoE routers do, measured after the fact from its run directory
//! (`robofl probe`): expert usage by task owner per layer and path, how well each expert
//! alone fits each owner, the paper's route-to-action coupling probes (instruction
//! substitution; uniformized and scrambled action routers), and FARD's reliability and
//! PCEA's weights over the rounds.
//!
//! Every owner's tasks (each client's family, then each task of the server's group) are
//! recorded afresh from a probe seed of their own (never the training seed: the routers
//! meet these episodes for the first time), cut into frames, and passed through the
//! training forward of the server MoE at seeded flow times and noise. Each expert bank's
//! dense pre-top-k probabilities are read over the tokens the paper pools for its path
//! (U: valid observation and language tokens; G: valid latents; A: action tokens, not the
//! state token; the state projection: its one token) and averaged per layer and path.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::init::derive_seed;
use robofl_adapters::{tensor_store, ForwardContext, InterventionScope, ModulePath, RouteIntervention};
use robofl_data::frames::FrameSpec;
use robofl_data::{Demonstration, TrainingFrame};
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_federation::strategy::FederationError;
use robofl_model::batch::{Batcher, TrainingBatch};
use robofl_model::flow_matching;
use robofl_model::model::{is_action_head_path, is_adapter_path};
use robofl_model::routing::PoolingMasks;
use robofl_model::WorldActionModel;
use serde::Serialize;

use robofl_data::manifest::Manifest;
use robofl_data::suite::{TaskId, ACTION_DIM};
use robofl_federation::moe_checkpoint::MOE_FILE;
use robofl_model::checkpoint::{load_base, BASE_FILE};
use robofl_model::ModelConfig;

use crate::corpus::{Corpus, Silos};
use crate::run_dir::read_json;
use crate::{RunConfig, RunError};

mod canvas;
mod coupling;
mod dependence;
mod figures;
mod heatmap;
mod objective;
mod owner;
mod stakes;
pub use canvas::{series_colour, Axes};
pub use coupling::{coupling_probes, fard_reliability, pearson, Coupling, OwnerDisplacement};
pub use dependence::{
    phase_bin, time_bin, Contingency, DependenceAccumulator, RoutingDependence, TokenFactors, PHASE_BINS,
    TIME_BINS,
};
pub use figures::{
    coupling_figure, pcea_figure, probe_marker, rounds_figure, CouplingLayout, RoundEvidence, RoundsLayout,
};
pub use heatmap::{shade, usage_heatmap, weight_shade, weights_heatmap, Layout, WeightsLayout};
pub use objective::ServerObjective;
pub use owner::{owner_affinity, OwnerAffinity, OwnerRouting};
use owner::{top_expert, Accumulator};
pub use stakes::{router_stakes, RouterStakes, StakeWeightedOwnerShare};

/// One probed owner: its name, its expert slot (`None`: a server task) and its episodes or
/// frames.
pub type Owner<T> = (String, Option<usize>, Vec<T>);

/// Expert usage by owner: `groups[layer.path][owner]`, owners in [`RoutingProfile::owners`]
/// order.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RoutingProfile {
    pub owners: Vec<String>,
    /// Expert slot of each owner (`None`: the server group, which has no slot).
    pub slots: Vec<Option<usize>>,
    pub experts: usize,
    pub groups: BTreeMap<String, Vec<OwnerRouting>>,
    /// The same per router: `modules[module path][owner]` (a layer and path pools
    /// routers that read different tokens: Q/K/V read the layer's input, the output
    /// projection and MLP what attention brought in).
    pub modules: BTreeMap<String, Vec<OwnerRouting>>,
    /// Per layer and path, what the top-1 choice over the clients' families' tokens
    /// depends on: family, task, episode phase, flow time, token position.
    pub dependence: BTreeMap<String, RoutingDependence>,
}

impl RoutingProfile {
    /// Where the clients' families' tokens of `group` (a layer and path) go relative to
    /// their owners' slots.
    pub fn owner_affinity(&self, group: &str) -> Option<OwnerAffinity> {
        owner_affinity(&self.slots, self.groups.get(group)?)
    }

    /// The same for one router (`module`, a module path such as
    /// `layers.1.act.mlp.down_proj`).
    pub fn module_owner_affinity(&self, module: &str) -> Option<OwnerAffinity> {
        owner_affinity(&self.slots, self.modules.get(module)?)
    }
}

/// A base with the checkpoint's experts, routers and action head installed, for inference.
pub fn moe_model(base: &WorldActionModel, moe: &MoeCheckpoint) -> Result<WorldActionModel, RunError> {
    let model = base.clone().with_adapters(&moe.adapter_kind, 0);
    let model = tensor_store::apply(model, &moe.tensors, |p| is_adapter_path(p) || is_action_head_path(p))
        .map_err(FederationError::from)?;
    Ok(model.valid())
}

/// Frames of `demos` at every `stride`-th step, in order.
pub fn probe_frames(spec: &FrameSpec, demos: &[Demonstration], stride: usize) -> Vec<TrainingFrame> {
    demos.iter().flat_map(|d| (0..d.len()).step_by(stride.max(1)).map(move |t| spec.frame(d, t))).collect()
}

/// The task and episode phase of each frame [`probe_frames`] cuts from `demos`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameTag {
    pub task: TaskId,
    pub phase_bin: usize,
}

/// Each owner's [`FrameTag`]s, owners in the order of their frames.
pub type OwnerTags = Vec<Vec<FrameTag>>;

/// [`FrameTag`]s of [`probe_frames`]`(spec, demos, stride)`, in the same order.
pub fn probe_frame_tags(demos: &[Demonstration], stride: usize) -> Vec<FrameTag> {
    demos
        .iter()
        .flat_map(|d| {
            (0..d.len())
                .step_by(stride.max(1))
                .map(move |t| FrameTag { task: d.task, phase_bin: phase_bin(t, d.len()) })
        })
        .collect()
}

/// A layer and path's accumulators: its routers' merged, owner by owner.
fn by_routing_group(
    per_module: &BTreeMap<ModulePath, Vec<Accumulator>>,
) -> BTreeMap<String, Vec<Accumulator>> {
    let mut groups: BTreeMap<String, Vec<Accumulator>> = BTreeMap::new();
    for (module, accs) in per_module {
        let group = groups
            .entry(module.routing_group())
            .or_insert_with(|| accs.iter().map(|_| Accumulator::default()).collect());
        for (into, acc) in group.iter_mut().zip(accs) {
            into.merge(acc);
        }
    }
    groups
}

fn finished(accumulators: BTreeMap<String, Vec<Accumulator>>) -> BTreeMap<String, Vec<OwnerRouting>> {
    accumulators
        .into_iter()
        .map(|(g, accs)| (g, accs.into_iter().map(Accumulator::finish).collect()))
        .collect()
}

/// A route's probabilities on the host, token-major.
fn host_probabilities(probs: &Tensor<3>) -> Vec<f32> {
    probs.clone().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 probabilities")
}

/// One probe batch at seeded flow times: the batch, `t`, `x_t` and the target velocity.
pub(super) struct FlowBatch {
    batch: TrainingBatch,
    t: Vec<f32>,
    x_t: Tensor<3>,
    target: Tensor<3>,
}

/// `frames` in batches of `batch_size`, flow times and noise drawn from `seed`: the same
/// seed gives the same batches, so interventions compare like with like.
pub(super) fn flow_batches(
    model: &WorldActionModel,
    batcher: &Batcher,
    frames: &[TrainingFrame],
    batch_size: usize,
    seed: u64,
) -> Vec<FlowBatch> {
    let device = model.und_token_embed.val().device();
    let (h, a) = (model.config.chunk_size, model.config.action_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    frames
        .chunks(batch_size.max(1))
        .map(|chunk| {
            let refs: Vec<&TrainingFrame> = chunk.iter().collect();
            let batch = batcher.training(&refs, &device);
            let b = chunk.len();
            let t = flow_matching::sample_time(b, &mut rng);
            let noise = flow_matching::sample_noise([b, h, a], &mut rng, &device);
            let t_tensor = Tensor::<1>::from_floats(t.as_slice(), &device);
            let x_t = flow_matching::interpolate(batch.actions.clone(), noise.clone(), t_tensor);
            let target = flow_matching::target_velocity(batch.actions.clone(), noise);
            FlowBatch { batch, t, x_t, target }
        })
        .collect()
}

/// Mean action loss of `model` over `batches` (weighted by batch size) under `intervention`.
pub(super) fn action_loss(
    model: &WorldActionModel,
    batches: &[FlowBatch],
    intervention: Option<(InterventionScope, RouteIntervention)>,
) -> f64 {
    let (mut sum, mut n) = (0.0, 0.0);
    for fb in batches {
        let mut ctx = ForwardContext::eval();
        ctx.intervention = intervention;
        let pred = model.forward(&fb.batch.obs, fb.x_t.clone(), &fb.t, &mut ctx);
        let mse = flow_matching::masked_mse(pred.velocity, fb.target.clone(), fb.batch.action_mask.clone());
        let b = fb.t.len() as f64;
        sum += mse.into_scalar::<f32>() as f64 * b;
        n += b;
    }
    sum / f64::max(n, 1.0)
}

/// Expert usage of `model` (carrying expert banks) on each owner's frames, in batches of
/// `batch_size`, flow times and noise drawn from `seed`; `tags[owner]` are the
/// [`FrameTag`]s of that owner's frames (what the routing's dependence is measured on).
pub fn routing_profile(
    model: &WorldActionModel,
    batcher: &Batcher,
    owners: &[Owner<TrainingFrame>],
    tags: &[Vec<FrameTag>],
    batch_size: usize,
    seed: u64,
) -> RoutingProfile {
    let h = model.config.chunk_size;
    let mut per_module: BTreeMap<ModulePath, Vec<Accumulator>> = BTreeMap::new();
    let mut dependence: BTreeMap<String, DependenceAccumulator> = BTreeMap::new();
    let mut experts = 0;
    for (index, (name, slot, frames)) in owners.iter().enumerate() {
        let owner_tags = tags.get(index).map(Vec::as_slice).unwrap_or_default();
        let batches = flow_batches(model, batcher, frames, batch_size, derive_seed(seed, name));
        let mut redraw_rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &format!("{name}/redrawn noise")));
        for (batch_index, fb) in batches.into_iter().enumerate() {
            // The same frames and flow times with the noise drawn again: a choice made by
            // the task survives it, one made by the noise sample does not.
            let redrawn_routes = slot.map(|_| {
                let noise =
                    flow_matching::sample_noise(fb.target.dims(), &mut redraw_rng, &fb.target.device());
                let t = Tensor::<1>::from_floats(fb.t.as_slice(), &fb.target.device());
                let mut ctx = ForwardContext::eval();
                model.forward(
                    &fb.batch.obs,
                    flow_matching::interpolate(fb.batch.actions.clone(), noise, t),
                    &fb.t,
                    &mut ctx,
                );
                ctx.routes
            });
            let mut ctx = ForwardContext::eval();
            model.forward(&fb.batch.obs, fb.x_t, &fb.t, &mut ctx);
            let masks = PoolingMasks::new(&fb.batch.obs, h);
            for (route_index, route) in ctx.routes.iter().enumerate() {
                let [_, tokens, e] = route.probs.dims();
                experts = e;
                let keep = masks.pooled_tokens(route.module);
                let probs = host_probabilities(&route.probs);
                let router = &mut per_module
                    .entry(route.module)
                    .or_insert_with(|| (0..owners.len()).map(|_| Accumulator::default()).collect())[index];
                for (row, kept) in probs.chunks(e).zip(&keep) {
                    if *kept {
                        router.add(row);
                    }
                }
                if let Some(family) = slot {
                    let has_positions = route.module.triplet().is_some();
                    let acc = dependence.entry(route.module.routing_group()).or_default();
                    let module = route.module.to_string();
                    if let Some(other) = redrawn_routes.as_ref().and_then(|r| r.get(route_index)) {
                        let other = host_probabilities(&other.probs);
                        let pairs = probs.chunks(e).zip(other.chunks(e)).zip(&keep).filter(|(_, k)| **k);
                        for ((row, redrawn), _) in pairs {
                            acc.add_redraw(&module, top_expert(row) == top_expert(redrawn));
                        }
                    }
                    for (sample, (rows, kept)) in
                        probs.chunks(e * tokens).zip(keep.chunks(tokens)).enumerate()
                    {
                        let Some(tag) = owner_tags.get(batch_index * batch_size.max(1) + sample) else {
                            continue;
                        };
                        let kept_rows = rows.chunks(e).zip(kept).filter(|(_, k)| **k).map(|(r, _)| r);
                        for (position, row) in kept_rows.enumerate() {
                            let token = TokenFactors {
                                family: *family,
                                task: tag.task,
                                phase_bin: tag.phase_bin,
                                time_bin: time_bin(fb.t[sample]),
                                position: has_positions.then_some(position),
                            };
                            acc.add(&module, token, top_expert(row), e);
                        }
                    }
                }
            }
        }
    }
    RoutingProfile {
        owners: owners.iter().map(|(n, _, _)| n.clone()).collect(),
        slots: owners.iter().map(|(_, s, _)| *s).collect(),
        experts,
        groups: finished(by_routing_group(&per_module)),
        modules: finished(per_module.into_iter().map(|(m, accs)| (m.to_string(), accs)).collect()),
        dependence: dependence.into_iter().map(|(g, acc)| (g, acc.finish(experts))).collect(),
    }
}

/// How well each expert alone fits each owner's data: the flow-matching action loss with
/// every expert bank of every path forced to one slot, next to the loss under the
/// routers' own choice. A diagonal that is not clearly lower than the rest of its row
/// means the experts are not specialized enough for any routing to matter.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ExpertFit {
    pub owners: Vec<String>,
    pub slots: Vec<Option<usize>>,
    /// `routed[owner]`: action loss under the routers.
    pub routed: Vec<f64>,
    /// `forced[owner][slot]`: action loss with every token on `slot`.
    pub forced: Vec<Vec<f64>>,
}

pub fn expert_fit(
    model: &WorldActionModel,
    batcher: &Batcher,
    owners: &[Owner<TrainingFrame>],
    experts: usize,
    batch_size: usize,
    seed: u64,
) -> ExpertFit {
    let loss = |batches: &[FlowBatch], intervention: Option<RouteIntervention>| {
        action_loss(model, batches, intervention.map(|i| (InterventionScope::Every, i)))
    };
    let mut fit = ExpertFit {
        owners: owners.iter().map(|(n, _, _)| n.clone()).collect(),
        slots: owners.iter().map(|(_, s, _)| *s).collect(),
        routed: Vec::new(),
        forced: Vec::new(),
    };
    for (name, _, frames) in owners {
        let batches = flow_batches(model, batcher, frames, batch_size, derive_seed(seed, name));
        fit.routed.push(loss(&batches, None));
        fit.forced.push((0..experts).map(|e| loss(&batches, Some(RouteIntervention::Expert(e)))).collect());
    }
    fit
}

/// A finished (or interrupted) run directory opened for probing: its config, data, silos
/// and base.
pub struct ProbedRun {
    pub dir: PathBuf,
    pub config: RunConfig,
    pub corpus: Corpus,
    pub silos: Silos,
    pub base: WorldActionModel,
}

impl ProbedRun {
    pub fn open(dir: &Path) -> Result<Self, RunError> {
        let file = dir.join("config.json");
        let config: RunConfig = read_json(&file)?.ok_or_else(|| RunError::Io {
            file: file.clone(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "not a run directory (no config.json)"),
        })?;
        let config = config.recheck(&file.display().to_string())?;
        let model_config = ModelConfig::load(&config.model)?;
        let corpus = Corpus::load(&config, &model_config)?;
        let manifest = Manifest::load(&config.manifest)?;
        let silos = Silos::new(&manifest, &corpus.task_names())?;
        let base_file = crate::base::base_dir(&config, dir).join(BASE_FILE);
        if !base_file.exists() {
            return Err(RunError::Io {
                file: base_file,
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "the run's base checkpoint is missing",
                ),
            });
        }
        let base = load_base(&base_file, &robofl_model::default_device())?;
        Ok(ProbedRun { dir: dir.to_path_buf(), config, corpus, silos, base })
    }

    /// The server MoE checkpoint `method` saved after `round`.
    pub fn moe(&self, method: &str, round: usize) -> Result<MoeCheckpoint, RunError> {
        let file = self.dir.join(method).join(format!("round_{round:03}")).join(MOE_FILE);
        if !file.exists() {
            return Err(RunError::Io {
                file,
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no server MoE checkpoint (only MoSAIC methods save one, after each finished round)",
                ),
            });
        }
        let moe = MoeCheckpoint::load(&file)
            .map_err(|e| RunError::Config { file: file.display().to_string(), message: e.to_string() })?;
        if moe.model_config != self.base.config {
            return Err(RunError::Config {
                file: file.display().to_string(),
                message: format!("was trained on model '{}', not on this run's base", moe.model_config.name),
            });
        }
        Ok(moe)
    }

    /// The highest round with a server MoE checkpoint of `method`.
    pub fn last_moe_round(&self, method: &str) -> Option<usize> {
        (1..=self.config.rounds)
            .rev()
            .find(|r| self.dir.join(method).join(format!("round_{r:03}")).join(MOE_FILE).exists())
    }

    pub fn batcher(&self) -> Batcher {
        let dims = match self.corpus.io() {
            Some(io) => io.action_dim,
            None => ACTION_DIM,
        };
        Batcher::new(&self.base.config, dims)
    }

    fn frame_spec(&self) -> Result<FrameSpec, RunError> {
        Ok(match self.corpus {
            Corpus::Suite(_) => self.base.config.frame_spec()?,
            Corpus::Dataset { .. } => self.base.config.frame_spec_for_dataset(),
        })
    }

    /// Each client's family (by slot), then each task of the server's group apart, with
    /// its probe episodes: on the built-in suite `episodes` fresh ones per task from the
    /// probe seed, on a dataset its held-out episodes.
    pub fn owner_demos(&self, episodes: usize) -> Vec<Owner<Demonstration>> {
        let seed = derive_seed(self.config.seed, "probe/episodes");
        let names = self.corpus.task_names();
        let demos_of = |tasks: &[TaskId]| match &self.corpus {
            Corpus::Suite(_) => self.corpus.training(tasks, episodes, seed, 0.0),
            Corpus::Dataset { held_out, .. } => {
                held_out.iter().filter(|d| tasks.contains(&d.task)).cloned().collect()
            }
        };
        let clients = self
            .silos
            .clients
            .iter()
            .enumerate()
            .map(|(k, (name, tasks))| (name.clone(), Some(k), demos_of(tasks)));
        let server =
            self.silos.server.iter().map(|t| (format!("server: {}", names[*t]), None, demos_of(&[*t])));
        clients.chain(server).collect()
    }

    /// How many of the server's training episodes each owner of [`Self::owner_demos`]
    /// contributes: a client family only in the owner study
    /// ([`RunConfig::server_client_task_episodes`] per task), each server task its
    /// `episodes_per_task` (on a dataset, its training episodes).
    pub fn server_episodes(&self) -> Vec<usize> {
        let clients = self.silos.clients.iter().map(|(_, tasks)| match self.corpus {
            Corpus::Suite(_) => tasks.len() * self.config.server_client_task_episodes,
            Corpus::Dataset { .. } => 0,
        });
        let server = self.silos.server.iter().map(|t| match &self.corpus {
            Corpus::Suite(_) => self.config.episodes_per_task,
            Corpus::Dataset { train, .. } => train.iter().filter(|d| d.task == *t).count(),
        });
        clients.chain(server).collect()
    }

    /// Each owner's probe frames, and their [`FrameTag`]s.
    pub fn owner_frames(
        &self,
        episodes: usize,
        stride: usize,
    ) -> Result<(Vec<Owner<TrainingFrame>>, OwnerTags), RunError> {
        let spec = self.frame_spec()?;
        Ok(self
            .owner_demos(episodes)
            .into_iter()
            .map(|(name, slot, demos)| {
                let tags = probe_frame_tags(&demos, stride);
                ((name, slot, probe_frames(&spec, &demos, stride)), tags)
            })
            .unzip())
    }
}
