//! `robofl simulate`: a whole federation in one process — every client and the server
//! over the in-memory transport — for each configured method, from one config, then
//! closed-loop evaluation of what each method deploys.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::tensor::Device;
use robofl_adapters::init::derive_seed;
use robofl_adapters::{tensor_store, LoraConfig};
use robofl_data::frames::collect_demonstrations;
use robofl_data::io::PolicyIo;
use robofl_data::manifest::{Manifest, ManifestError};
use robofl_data::suite::{TaskId, TaskSuite, ACTION_DIM};
use robofl_data::Demonstration;
use robofl_lerobot::DatasetConfig;
use robofl_model::batch::Batcher;
use robofl_model::model::{is_action_head_path, is_adapter_path};
use robofl_model::optim::OptimConfig;
use robofl_model::policy::{self, EvalConfig, TaskResult};
use robofl_model::{ModelConfig, WorldActionModel};
use serde::{Deserialize, Serialize};

use crate::client::Client;
use crate::comm::{resources, CommMethod};
use crate::engine::{run_rounds, EngineConfig, InMemoryTransport, RoundRecord};
use crate::fedavg::FedAvg;
use crate::fedmoe::FedMoe;
use crate::learner::{Learner, ServerSetup};
use crate::moe_checkpoint::{MoeCheckpoint, MOE_FILE};
use crate::mosaic::{Mosaic, MosaicConfig};
use crate::strategy::{ArtifactSink, Deployment, FederationError, Strategy};

const DEFAULT: &str = include_str!("../../../configs/simulate/builtin.toml");

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseConfig {
    pub checkpoint: String,
    pub pretrain_steps: usize,
    pub pretrain_batch_size: usize,
    pub pretrain_lr: f64,
    pub pretrain_noise: f32,
    pub pretrain_episodes: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FedMoeConfig {
    pub experts: usize,
    pub client_experts: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateConfig {
    pub model: String,
    pub manifest: String,
    pub seed: u64,
    pub methods: Vec<String>,
    pub rounds: usize,
    /// L, local steps per round.
    pub local_steps: usize,
    /// M, server steps per round.
    pub server_steps: usize,
    pub client_batch_size: usize,
    pub server_batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    pub final_lr: f64,
    /// Warm-up steps as a fraction of each optimizer's total steps.
    pub warmup_fraction: f64,
    pub episodes_per_task: usize,
    pub min_participants: usize,
    pub eval_episodes: usize,
    pub eval_execute: usize,
    pub base: BaseConfig,
    pub lora: LoraConfig,
    pub mosaic: MosaicConfig,
    pub fedmoe: FedMoeConfig,
    /// Train on a LeRobot dataset instead of the built-in suite (the manifest's task
    /// names are the dataset's task strings). Evaluation is then the held-out action
    /// error of `eval_holdout_episodes` episodes per task.
    #[serde(default)]
    pub dataset: Option<DatasetConfig>,
    #[serde(default = "default_holdout")]
    pub eval_holdout_episodes: usize,
}

fn default_holdout() -> usize {
    1
}

pub const METHODS: [&str; 8] =
    ["centralized", "fedavg", "fedmoe", "fedvla", "forgevla", "mosaic", "mosaic-fard", "mosaic-fard-pcea"];

#[derive(Debug, thiserror::Error)]
pub enum SimulateError {
    #[error("{file}: {message}")]
    Config { file: String, message: String },
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Federation(#[from] FederationError),
    #[error("{0}")]
    Model(#[from] robofl_model::config::ConfigError),
    #[error(transparent)]
    Checkpoint(#[from] robofl_model::checkpoint::CheckpointError),
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Dataset(#[from] robofl_lerobot::LeRobotError),
}

impl SimulateConfig {
    pub fn embedded_default() -> Self {
        Self::parse(DEFAULT, "configs/simulate/builtin.toml").expect("the embedded default is valid")
    }

    pub fn parse(text: &str, file: &str) -> Result<Self, SimulateError> {
        let c: SimulateConfig = toml::from_str(text)
            .map_err(|e| SimulateError::Config { file: file.into(), message: e.to_string() })?;
        let bad = |message: String| Err(SimulateError::Config { file: file.into(), message });
        for m in &c.methods {
            if !METHODS.contains(&m.as_str()) {
                return bad(format!("methods: unknown method '{m}' (known: {})", METHODS.join(", ")));
            }
        }
        if c.rounds == 0 {
            return bad("rounds: must be at least 1".into());
        }
        if c.server_steps == 0 && c.methods.iter().any(|m| m == "mosaic-fard-pcea") {
            return bad(
                "methods: mosaic-fard-pcea needs server_steps > 0 (PCEA's evidence is the routing of \
                        the server's refinement steps)"
                    .into(),
            );
        }
        if c.client_batch_size == 0 || c.server_batch_size == 0 {
            return bad("client_batch_size and server_batch_size must be at least 1".into());
        }
        Ok(c)
    }

    pub fn load(file: &Path) -> Result<Self, SimulateError> {
        let text = std::fs::read_to_string(file)
            .map_err(|source| SimulateError::Io { file: file.to_path_buf(), source })?;
        Self::parse(&text, &file.display().to_string())
    }

    fn optim(&self, total_steps: usize) -> OptimConfig {
        OptimConfig {
            lr: self.lr,
            final_lr: self.final_lr,
            warmup_steps: (self.warmup_fraction * total_steps as f64).round() as usize,
            decay_steps: total_steps,
            ..OptimConfig::default()
        }
    }
}

/// One method's outcome.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: String,
    /// What `overall` and `per_family` measure: `success` (closed loop, built-in suite)
    /// or `held_out_action_mse` (a dataset; lower is better).
    #[serde(default = "success_metric")]
    pub metric: String,
    pub overall: f64,
    pub per_family: BTreeMap<String, f64>,
    pub per_task: Vec<TaskResult>,
    /// Logical MiB per client and round, up + down (fp32).
    pub mib_per_round: f64,
    pub trainable_client_params: usize,
    pub train_seconds: f64,
    pub rounds: Vec<RoundRecord>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SimulationReport {
    pub config: SimulateConfig,
    pub base: MethodResult,
    pub methods: Vec<MethodResult>,
    pub peak_rss_mib: Option<f64>,
}

fn success_metric() -> String {
    "success".into()
}

/// Progress events for the command line.
pub enum Progress<'a> {
    Stage(String),
    Round { method: &'a str, record: &'a RoundRecord },
}

/// Writes each round's server MoE checkpoint to `<run>/<method>/round_XXX/`.
pub struct RunArtifacts {
    pub dir: PathBuf,
}

impl ArtifactSink for RunArtifacts {
    fn save_moe(&mut self, checkpoint: &MoeCheckpoint) -> Result<(), FederationError> {
        let dir = self.dir.join(format!("round_{:03}", checkpoint.round));
        std::fs::create_dir_all(&dir)
            .map_err(|e| FederationError::Artifact { file: dir.clone(), message: e.to_string() })?;
        let file = dir.join(MOE_FILE);
        checkpoint.save(&file).map_err(|e| FederationError::Artifact { file, message: e.to_string() })
    }
}

fn write_json(file: &Path, value: &impl Serialize) -> Result<(), SimulateError> {
    let text = serde_json::to_string_pretty(value).expect("serializable");
    tensor_store::write_atomically(file, text.as_bytes())
        .map_err(|source| SimulateError::Io { file: file.into(), source })
}

struct Silos {
    clients: Vec<(String, Vec<TaskId>)>,
    server: Vec<TaskId>,
}

fn silos(manifest: &Manifest, task_names: &[String]) -> Result<Silos, SimulateError> {
    manifest.check_against(task_names.iter().map(String::as_str))?;
    let ids = |names: &[String]| {
        names
            .iter()
            .map(|n| task_names.iter().position(|t| t == n).expect("checked against the tasks"))
            .collect()
    };
    Ok(Silos {
        clients: manifest
            .clients
            .iter()
            .enumerate()
            .map(|(k, c)| (manifest.client_name(k), ids(&c.tasks)))
            .collect(),
        server: ids(&manifest.server.tasks),
    })
}

/// What a simulation trains and evaluates on.
enum Corpus {
    /// The built-in suite: demonstrations recorded on demand, closed-loop evaluation.
    Suite(TaskSuite),
    /// A LeRobot dataset: recorded training episodes, held-out episodes per task, and the
    /// I/O contract its policies are served under.
    Dataset { tasks: Vec<String>, train: Vec<Demonstration>, held_out: Vec<Demonstration>, io: Box<PolicyIo> },
}

impl Corpus {
    fn load(config: &SimulateConfig, model: &ModelConfig) -> Result<Self, SimulateError> {
        let Some(dataset) = &config.dataset else { return Ok(Corpus::Suite(TaskSuite::builtin())) };
        let loaded = robofl_lerobot::load_demonstrations(dataset, &model.frame_spec_for_dataset(), None)?;
        let (mut train, mut held_out) = (Vec::new(), Vec::new());
        for task in 0..loaded.tasks.len() {
            let episodes: Vec<&Demonstration> =
                loaded.demonstrations.iter().filter(|d| d.task == task).collect();
            // Keep at least one episode of every task for training.
            let hold = config.eval_holdout_episodes.min(episodes.len().saturating_sub(1));
            let (t, h) = episodes.split_at(episodes.len() - hold);
            train.extend(t.iter().map(|d| (*d).clone()));
            held_out.extend(h.iter().map(|d| (*d).clone()));
        }
        Ok(Corpus::Dataset { tasks: loaded.tasks, train, held_out, io: Box::new(loaded.io) })
    }

    fn task_names(&self) -> Vec<String> {
        match self {
            Corpus::Suite(suite) => suite.tasks.iter().map(|t| t.name.clone()).collect(),
            Corpus::Dataset { tasks, .. } => tasks.clone(),
        }
    }

    /// Training demonstrations of `tasks` (the suite records `episodes` per task).
    fn training(&self, tasks: &[TaskId], episodes: usize, seed: u64, noise: f32) -> Vec<Demonstration> {
        match self {
            Corpus::Suite(suite) => collect_demonstrations(suite, tasks, episodes, seed, noise),
            Corpus::Dataset { train, .. } => {
                train.iter().filter(|d| tasks.contains(&d.task)).cloned().collect()
            }
        }
    }

    fn io(&self) -> Option<&PolicyIo> {
        match self {
            Corpus::Suite(_) => None,
            Corpus::Dataset { io, .. } => Some(io),
        }
    }
}

/// `policy_io.json` beside a checkpoint trained on a dataset (what `robofl serve` reads);
/// nothing for the built-in suite.
pub fn write_policy_io(dir: &Path, io: Option<&PolicyIo>) -> Result<(), SimulateError> {
    match io {
        Some(io) => write_json(&dir.join(robofl_data::io::POLICY_IO_FILE), io),
        None => Ok(()),
    }
}

/// A per-round JSON-lines log (a method's `rounds.jsonl`, a server's `wire.jsonl`): one
/// record per finished round, rewritten whole after each round (temporary file, then
/// rename), so a crash leaves the last finished round's log intact.
pub struct RoundLog {
    file: PathBuf,
    text: String,
}

impl RoundLog {
    /// `method_dir/rounds.jsonl`, starting from the records of rounds already finished.
    pub fn new(method_dir: &Path, earlier: &[RoundRecord]) -> Self {
        let text = earlier.iter().map(|r| serde_json::to_string(r).expect("serializable") + "\n").collect();
        RoundLog { file: method_dir.join("rounds.jsonl"), text }
    }

    /// `file`, continuing after the lines it already holds (none if it does not exist).
    pub fn continuing(file: &Path) -> Self {
        RoundLog { file: file.to_path_buf(), text: std::fs::read_to_string(file).unwrap_or_default() }
    }

    pub fn append(&mut self, record: &impl Serialize) -> Result<(), FederationError> {
        self.text.push_str(&serde_json::to_string(record).expect("serializable"));
        self.text.push('\n');
        tensor_store::write_atomically(&self.file, self.text.as_bytes())
            .map_err(|e| FederationError::Artifact { file: self.file.clone(), message: e.to_string() })
    }
}

/// The base model: loaded, or pretrained into `<run>/base/`.
fn base_model(
    config: &SimulateConfig,
    corpus: &Corpus,
    run_dir: &Path,
    device: &Device,
    progress: &mut dyn FnMut(Progress),
) -> Result<WorldActionModel, SimulateError> {
    use robofl_model::checkpoint::{load_base, save_base, BASE_FILE};
    let dir = if config.base.checkpoint.is_empty() {
        run_dir.join("base")
    } else {
        PathBuf::from(&config.base.checkpoint)
    };
    let file = dir.join(BASE_FILE);
    if file.exists() {
        progress(Progress::Stage(format!("base: loading {}", file.display())));
        return Ok(load_base(&file, device)?);
    }
    if !config.base.checkpoint.is_empty() {
        return Err(SimulateError::Io {
            file,
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "base checkpoint not found"),
        });
    }
    let b = &config.base;
    progress(Progress::Stage(format!(
        "base: pretraining {} steps (all weights, action noise {})",
        b.pretrain_steps, b.pretrain_noise
    )));
    let model_config = ModelConfig::load(&config.model)?;
    let tasks: Vec<TaskId> = (0..corpus.task_names().len()).collect();
    let demos =
        corpus.training(&tasks, b.pretrain_episodes, derive_seed(config.seed, "pretrain"), b.pretrain_noise);
    let model =
        WorldActionModel::new(&model_config, &robofl_adapters::AdapterKind::None, config.seed, device)
            .with_scope(robofl_model::TrainScope::Full);
    let optim = OptimConfig {
        lr: b.pretrain_lr,
        warmup_steps: b.pretrain_steps / 20,
        decay_steps: b.pretrain_steps,
        ..OptimConfig::default()
    };
    let train = robofl_model::trainer::TrainConfig {
        steps: b.pretrain_steps,
        batch_size: b.pretrain_batch_size,
        seed: config.seed,
    };
    let (model, _, _) = robofl_model::trainer::fit(model, demos, optim, &train, |_| {})?;
    std::fs::create_dir_all(&dir).map_err(|source| SimulateError::Io { file: dir.clone(), source })?;
    save_base(&file, &model)?;
    write_policy_io(&dir, corpus.io())?;
    Ok(load_base(&file, device)?)
}

fn owner_tasks(silos: &Silos) -> Vec<(Option<usize>, Vec<TaskId>)> {
    let mut out: Vec<(Option<usize>, Vec<TaskId>)> =
        silos.clients.iter().enumerate().map(|(k, (_, t))| (Some(k), t.clone())).collect();
    out.push((None, silos.server.clone()));
    out
}

/// Each owner's tasks evaluated with its adapter: closed-loop success on the built-in
/// suite, held-out action error on a dataset.
fn evaluate_deployment(
    base: &WorldActionModel,
    deployment: Option<&Deployment>,
    silos: &Silos,
    corpus: &Corpus,
    config: &SimulateConfig,
) -> Result<Vec<TaskResult>, SimulateError> {
    let eval = EvalConfig { episodes: config.eval_episodes, execute: config.eval_execute, seed: config.seed };
    let mut results = Vec::new();
    for (owner, tasks) in owner_tasks(silos) {
        let model = match deployment {
            None => base.clone(),
            Some(d) => {
                let a = d.for_owner(owner);
                let all = tensor_store::merged(&a.adapter, &a.head);
                let m = base.clone().with_adapters(&a.kind, 0);
                tensor_store::apply(m, &all, |p| is_adapter_path(p) || is_action_head_path(p))
                    .map_err(FederationError::from)?
            }
        };
        let model = model.valid();
        match corpus {
            Corpus::Suite(suite) => {
                let batcher = Batcher::new(&base.config, ACTION_DIM);
                let spec = base.config.frame_spec()?;
                results.extend(policy::evaluate(&model, &batcher, &spec, suite, &tasks, &eval));
            }
            Corpus::Dataset { tasks: names, held_out, io, .. } => {
                let batcher = Batcher::new(&base.config, io.action_dim);
                let spec = base.config.frame_spec_for_dataset();
                let demos: Vec<Demonstration> =
                    held_out.iter().filter(|d| tasks.contains(&d.task)).cloned().collect();
                let owner_name = match owner {
                    Some(k) => silos.clients[k].0.clone(),
                    None => "server".to_string(),
                };
                for (task, mse) in
                    policy::held_out_action_error(&model, &batcher, &spec, &demos, 4, config.seed)
                {
                    results.push(TaskResult {
                        task: names[task].clone(),
                        family: owner_name.clone(),
                        successes: 0,
                        episodes: demos.iter().filter(|d| d.task == task).count(),
                        action_mse: Some(mse),
                    });
                }
            }
        }
    }
    let names = corpus.task_names();
    results.sort_by_key(|r| names.iter().position(|n| *n == r.task));
    Ok(results)
}

/// Mean success, or mean held-out action error when the results carry one.
fn mean_metric(results: &[TaskResult]) -> f64 {
    let errors: Vec<f64> = results.iter().filter_map(|r| r.action_mse).collect();
    if errors.is_empty() {
        policy::mean_success(results)
    } else {
        errors.iter().sum::<f64>() / errors.len() as f64
    }
}

fn summarize(method: &str, results: Vec<TaskResult>) -> MethodResult {
    let mut families: BTreeMap<String, Vec<TaskResult>> = BTreeMap::new();
    for r in &results {
        families.entry(r.family.clone()).or_default().push(r.clone());
    }
    let metric =
        if results.iter().any(|r| r.action_mse.is_some()) { "held_out_action_mse" } else { "success" };
    MethodResult {
        method: method.to_string(),
        metric: metric.to_string(),
        overall: mean_metric(&results),
        per_family: families.into_iter().map(|(f, rs)| (f, mean_metric(&rs))).collect(),
        per_task: results,
        mib_per_round: 0.0,
        trainable_client_params: 0,
        train_seconds: 0.0,
        rounds: Vec::new(),
    }
}

fn comm_method(method: &str) -> CommMethod {
    CommMethod::parse(method).expect("validated method names")
}

/// Create `run_dir` for `config`, or check that an existing run there was started with the
/// same config (the method list aside), and record it in `config.json`.
pub fn claim_run_dir(config: &SimulateConfig, run_dir: &Path) -> Result<(), SimulateError> {
    std::fs::create_dir_all(run_dir).map_err(|source| SimulateError::Io { file: run_dir.into(), source })?;
    check_run_config(config, run_dir)?;
    write_json(&run_dir.join("config.json"), config)
}

/// The run directory's saved config must match `config` (the method list may differ:
/// each method's outcome depends only on its own name and the rest of the config).
fn check_run_config(config: &SimulateConfig, run_dir: &Path) -> Result<(), SimulateError> {
    let file = run_dir.join("config.json");
    let Ok(text) = std::fs::read_to_string(&file) else { return Ok(()) };
    let saved: SimulateConfig = serde_json::from_str(&text).map_err(|e| SimulateError::Config {
        file: file.display().to_string(),
        message: format!("unreadable saved config: {e}"),
    })?;
    let comparable = |c: &SimulateConfig| SimulateConfig { methods: Vec::new(), ..c.clone() };
    if comparable(&saved) != comparable(config) {
        return Err(SimulateError::Config {
            file: file.display().to_string(),
            message: "this run directory was started with a different config; resume it with the same \
                      config or choose another --out"
                .into(),
        });
    }
    Ok(())
}

fn read_json<T: serde::de::DeserializeOwned>(file: &Path) -> Result<Option<T>, SimulateError> {
    match std::fs::read_to_string(file) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| SimulateError::Config {
            file: file.display().to_string(),
            message: format!("unreadable: {e}"),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(SimulateError::Io { file: file.into(), source }),
    }
}

/// `<method>/state/latest.json`: the last round whose state is complete on disk.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct LatestRound {
    pub round: usize,
    pub train_seconds: f64,
    pub records: Vec<RoundRecord>,
}

pub fn round_state_dir(method_dir: &Path, round: usize) -> PathBuf {
    method_dir.join("state").join(format!("round_{round:03}"))
}

/// Persist the state after `latest.round`: every participant's file first, then
/// `latest.json` (the commit point), then older rounds' state (and every other folder
/// under `state/`, such as the uploads a networked server kept for that round) is removed.
pub fn save_round_state(
    method_dir: &Path,
    latest: &LatestRound,
    strategy: &dyn Strategy,
    clients: &[Client],
) -> Result<(), FederationError> {
    let dir = round_state_dir(method_dir, latest.round);
    let artifact = |file: &Path, e: &dyn std::fmt::Display| FederationError::Artifact {
        file: file.to_path_buf(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(&dir).map_err(|e| artifact(&dir, &e))?;
    strategy.save_state().save(&dir.join("strategy.safetensors"))?;
    for c in clients {
        c.save_state().save(&dir.join(format!("client_{}.safetensors", c.id)))?;
    }
    let file = method_dir.join("state").join("latest.json");
    let text = serde_json::to_string(latest).expect("serializable");
    tensor_store::write_atomically(&file, text.as_bytes()).map_err(|e| artifact(&file, &e))?;
    for entry in std::fs::read_dir(method_dir.join("state")).map_err(|e| artifact(&dir, &e))?.flatten() {
        let path = entry.path();
        if path.is_dir() && path != dir {
            std::fs::remove_dir_all(&path).map_err(|e| artifact(&path, &e))?;
        }
    }
    Ok(())
}

/// Round `record` is finished after `train_seconds` in all: persist the state after it
/// ([`save_round_state`], the commit point), then append it to the method's log.
pub fn commit_round(
    method_dir: &Path,
    latest: &mut LatestRound,
    record: &RoundRecord,
    train_seconds: f64,
    strategy: &dyn Strategy,
    clients: &[Client],
    log: &mut RoundLog,
) -> Result<(), FederationError> {
    latest.round = record.round;
    latest.train_seconds = train_seconds;
    latest.records.push(record.clone());
    save_round_state(method_dir, latest, strategy, clients)?;
    log.append(record)
}

/// Restore the strategy and clients from the last complete round, if any.
pub fn restore_round_state(
    method_dir: &Path,
    strategy: &mut dyn Strategy,
    clients: &mut [Client],
) -> Result<Option<LatestRound>, SimulateError> {
    let Some(latest) = read_json::<LatestRound>(&method_dir.join("state").join("latest.json"))? else {
        return Ok(None);
    };
    let dir = round_state_dir(method_dir, latest.round);
    let load = |file: PathBuf| crate::state::StateBlob::load(&file).map_err(FederationError::from);
    strategy.restore_state(&load(dir.join("strategy.safetensors"))?)?;
    for c in clients.iter_mut() {
        let state = load(dir.join(format!("client_{}.safetensors", c.id)))?;
        c.restore_state(&state).map_err(FederationError::from)?;
    }
    Ok(Some(latest))
}

/// Write what each task owner deploys to `<method>/deployment/` (`server.safetensors`,
/// `client_K.safetensors`), in the adapter-checkpoint layout `robofl eval --adapter` reads.
fn save_deployment(
    method_dir: &Path,
    deployment: &Deployment,
    config: &ModelConfig,
) -> Result<(), SimulateError> {
    use robofl_model::checkpoint::save_adapter_tensors;
    let dir = method_dir.join("deployment");
    let save = |name: String, a: &crate::strategy::DeployedAdapter| {
        save_adapter_tensors(&dir.join(name), &tensor_store::merged(&a.adapter, &a.head), &a.kind, config)
    };
    save("server.safetensors".into(), &deployment.server)?;
    for (k, a) in deployment.clients.iter().enumerate() {
        save(format!("client_{k}.safetensors"), a)?;
    }
    Ok(())
}

/// Everything a method's federation is built from, shared by `simulate` and by the
/// networked `robofl server` / `robofl client` (so both build bit-identical strategies
/// and clients from one config).
pub struct FederationParts {
    pub config: SimulateConfig,
    corpus: Corpus,
    silos: Silos,
    pub base: WorldActionModel,
    client_demos: Vec<Arc<[Demonstration]>>,
    server_demos: Arc<[Demonstration]>,
    experts: usize,
    client_experts: usize,
}

impl FederationParts {
    /// Load the data and silos and load (or pretrain into `run_dir/base`) the base.
    pub fn open(
        config: &SimulateConfig,
        run_dir: &Path,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Self, SimulateError> {
        let model_config = ModelConfig::load(&config.model)?;
        let corpus = Corpus::load(config, &model_config)?;
        let manifest = Manifest::load(&config.manifest)?;
        let silos = silos(&manifest, &corpus.task_names())?;
        if silos.server.is_empty() && config.server_steps > 0 {
            return Err(SimulateError::Config {
                file: config.manifest.clone(),
                message: format!(
                    "the server group has no tasks, but server_steps = {}: the server refines on its own data \
                     (give it tasks or set server_steps = 0)",
                    config.server_steps
                ),
            });
        }
        let k = silos.clients.len();
        let device = robofl_model::default_device();
        let base = base_model(config, &corpus, run_dir, &device.autodiff(), progress)?;
        let data_seed = derive_seed(config.seed, "demonstrations");
        let demos_of = |tasks: &[TaskId]| -> Arc<[Demonstration]> {
            corpus.training(tasks, config.episodes_per_task, data_seed, 0.0).into()
        };
        let client_demos: Vec<Arc<[Demonstration]>> =
            silos.clients.iter().map(|(_, t)| demos_of(t)).collect();
        let server_demos = demos_of(&silos.server);
        let experts = if config.fedmoe.experts == 0 { k } else { config.fedmoe.experts };
        let client_experts = if config.fedmoe.client_experts == 0 {
            (experts / 2).max(1)
        } else {
            config.fedmoe.client_experts
        };
        Ok(FederationParts {
            config: config.clone(),
            corpus,
            silos,
            base,
            client_demos,
            server_demos,
            experts,
            client_experts,
        })
    }

    pub fn clients(&self) -> usize {
        self.silos.clients.len()
    }

    /// The server strategy of a federated `method` (not `centralized`).
    pub fn strategy(&self, method: &str) -> Result<Box<dyn Strategy>, SimulateError> {
        let config = &self.config;
        let k = self.clients();
        let setup = ServerSetup {
            base: &self.base,
            demos: self.server_demos.clone(),
            optim: config.optim(config.rounds * config.server_steps),
            steps: config.server_steps,
            batch_size: config.server_batch_size,
            seed: derive_seed(config.seed, method),
        };
        Ok(match method {
            "fedavg" => Box::new(FedAvg::new(config.lora.clone(), setup)?),
            "forgevla" => Box::new(FedAvg::forgevla(config.lora.clone(), setup)?),
            "fedmoe" => Box::new(FedMoe::new(
                config.lora.clone(),
                k,
                self.experts,
                self.client_experts,
                config.mosaic.top_k,
                setup,
            )?),
            "fedvla" => {
                Box::new(FedMoe::fedvla(config.lora.clone(), k, self.experts, config.mosaic.top_k, setup)?)
            }
            mosaic => {
                let mosaic_config = MosaicConfig {
                    fard: mosaic != "mosaic",
                    pcea: mosaic == "mosaic-fard-pcea",
                    ..config.mosaic.clone()
                };
                Box::new(Mosaic::new(mosaic, mosaic_config, config.lora.clone(), k, setup)?)
            }
        })
    }

    /// Client `id` of a federated `method`: its silo's data and its seeds.
    pub fn client(&self, method: &str, id: usize) -> Result<Client, SimulateError> {
        let config = &self.config;
        let (name, _) = self.silos.clients.get(id).ok_or_else(|| SimulateError::Config {
            file: config.manifest.clone(),
            message: format!("there is no client {id} (the manifest has {})", self.clients()),
        })?;
        let client_seed = derive_seed(derive_seed(config.seed, method), &format!("client{id}"));
        let learner = Learner::new(
            &self.base,
            &robofl_adapters::AdapterKind::None,
            self.client_demos[id].clone(),
            config.optim(config.rounds * config.local_steps),
            config.client_batch_size,
            client_seed,
        )?;
        Ok(Client::new(id, name.clone(), learner, config.local_steps, config.mosaic.lambda_aux, client_seed))
    }

    /// The engine settings of this federation.
    pub fn engine(&self, completed_rounds: usize) -> EngineConfig {
        let k = self.clients();
        EngineConfig {
            rounds: self.config.rounds,
            clients: k,
            min_participants: self.config.min_participants.min(k),
            completed_rounds,
        }
    }

    /// Write a deployment (and the data contract) under `method_dir/deployment/`.
    pub fn save_deployment(&self, method_dir: &Path, deployment: &Deployment) -> Result<(), SimulateError> {
        save_deployment(method_dir, deployment, &self.base.config)?;
        write_policy_io(&method_dir.join("deployment"), self.corpus.io())
    }
}

/// Run every configured method; artifacts go under `run_dir`. A run directory that
/// already holds part of a run with the same config is resumed: the base checkpoint and
/// its evaluation are reused, finished methods are read back from their `result.json`,
/// and a method interrupted mid-federation continues after its last finished round.
pub fn simulate(
    config: &SimulateConfig,
    run_dir: &Path,
    mut progress: impl FnMut(Progress),
) -> Result<SimulationReport, SimulateError> {
    claim_run_dir(config, run_dir)?;
    let parts = FederationParts::open(config, run_dir, &mut progress)?;
    let FederationParts { corpus, silos, base, client_demos, server_demos, experts, client_experts, .. } =
        &parts;
    let k = silos.clients.len();
    let eval_base = base.clone().valid();
    let base_result_file = run_dir.join("base").join("result.json");
    let base_result = match read_json::<MethodResult>(&base_result_file)? {
        Some(r) => r,
        None => {
            progress(Progress::Stage("base: evaluating".into()));
            let r = summarize("base", evaluate_deployment(&eval_base, None, silos, corpus, config)?);
            write_json(&base_result_file, &r)?;
            r
        }
    };
    let (experts, client_experts) = (*experts, *client_experts);

    let mut results = Vec::new();
    for method in &config.methods {
        let method_dir = run_dir.join(method);
        let result_file = method_dir.join("result.json");
        if let Some(done) = read_json::<MethodResult>(&result_file)? {
            progress(Progress::Stage(format!(
                "{method}: finished earlier, read from {}",
                result_file.display()
            )));
            results.push(done);
            continue;
        }
        let started = Instant::now();
        std::fs::create_dir_all(&method_dir)
            .map_err(|source| SimulateError::Io { file: method_dir.clone(), source })?;
        progress(Progress::Stage(format!("{method}: training")));
        let seed = derive_seed(config.seed, method);
        let (deployment, rounds, earlier_seconds) = if method == "centralized" {
            let mut pooled: Vec<Demonstration> =
                client_demos.iter().flat_map(|d| d.iter().cloned()).collect();
            pooled.extend(server_demos.iter().cloned());
            let steps = config.rounds * (k * config.local_steps + config.server_steps);
            let (d, _) = crate::centralized::train_centralized(
                base,
                config.lora.clone(),
                pooled.into(),
                config.optim(steps),
                steps,
                config.client_batch_size,
                seed,
            )?;
            (d, Vec::new(), 0.0)
        } else {
            let mut strategy = parts.strategy(method)?;
            let mut clients = (0..k).map(|id| parts.client(method, id)).collect::<Result<Vec<_>, _>>()?;
            let mut latest = match restore_round_state(&method_dir, strategy.as_mut(), &mut clients)? {
                Some(l) => {
                    progress(Progress::Stage(format!("{method}: resuming after round {}", l.round)));
                    l
                }
                None => LatestRound { round: 0, train_seconds: 0.0, records: Vec::new() },
            };
            let earlier_seconds = latest.train_seconds;
            let mut transport = InMemoryTransport::new(clients);
            let engine = parts.engine(latest.round.min(config.rounds));
            let mut artifacts = RunArtifacts { dir: method_dir.clone() };
            let mut log = RoundLog::new(&method_dir, &latest.records);
            run_rounds(
                strategy.as_mut(),
                &mut transport,
                &engine,
                &mut artifacts,
                |r, strategy, transport| {
                    let seconds = earlier_seconds + started.elapsed().as_secs_f64();
                    commit_round(
                        &method_dir,
                        &mut latest,
                        r,
                        seconds,
                        strategy,
                        &transport.clients,
                        &mut log,
                    )?;
                    progress(Progress::Round { method, record: r });
                    Ok(())
                },
            )?;
            (strategy.deployment(), latest.records, earlier_seconds)
        };
        let train_seconds = earlier_seconds + started.elapsed().as_secs_f64();
        parts.save_deployment(&method_dir, &deployment)?;
        progress(Progress::Stage(format!("{method}: evaluating")));
        let mut result =
            summarize(method, evaluate_deployment(&eval_base, Some(&deployment), silos, corpus, config)?);
        let res = resources(&base.config, comm_method(method), &config.lora, experts, client_experts);
        result.mib_per_round =
            rounds.first().map(|r| r.mib_down_per_client + r.mib_up_per_client).unwrap_or(0.0);
        result.trainable_client_params = res.trainable_client_params;
        result.train_seconds = train_seconds;
        result.rounds = rounds;
        write_json(&result_file, &result)?;
        results.push(result);
    }
    let report = SimulationReport {
        config: config.clone(),
        base: base_result,
        methods: results,
        peak_rss_mib: peak_rss_mib(),
    };
    write_json(&run_dir.join("report.json"), &report)?;
    Ok(report)
}

/// The process's peak resident set (Linux `VmHWM`).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
