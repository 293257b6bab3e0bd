//! `robofl`: federated expert assembly of world-action models.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use robofl_adapters::{AdapterKind, LoraConfig};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{Family, TaskId, TaskSuite, ACTION_DIM};
use robofl_model::batch::Batcher;
use robofl_model::checkpoint::{self, ADAPTER_FILE, BASE_FILE, OPTIMIZER_FILE};
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::policy::{self, EvalConfig, TaskResult};
use robofl_model::trainer::{self, StepLog, TrainConfig};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

mod network;

#[derive(Parser)]
#[command(name = "robofl", version, about = "Federated expert assembly of world-action models")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum AdapterChoice {
    Lora,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum WeightsChoice {
    /// PCEA's path-consensus weights from the checkpoint's evidence.
    Pcea,
    /// 1/E (vanilla MoSAIC).
    Uniform,
}

#[derive(clap::Args, Clone)]
struct DataArgs {
    /// Tasks: `all`, or a comma-separated list of task names (and, on the built-in suite,
    /// family names: reach, press, push, pick-place).
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Demonstrations recorded per task (built-in suite).
    #[arg(long, default_value_t = 24)]
    episodes: usize,
    /// Train on this LeRobot dataset (v3.0 or v2.1 root) instead of the built-in suite.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Dataset image feature for each model view slot, comma-separated (`masked` for an
    /// empty slot); default: the dataset's image features in order.
    #[arg(long)]
    views: Option<String>,
    /// Dataset state feature.
    #[arg(long, default_value = "observation.state")]
    state: String,
    /// Dataset action feature.
    #[arg(long, default_value = "action")]
    action: String,
    #[arg(long, value_enum, default_value = "mean-std")]
    normalization: NormalizationChoice,
    /// Absolute actions, or actions relative to the state (leading --delta-dims dims).
    #[arg(long, value_enum, default_value = "absolute")]
    actions: ActionChoice,
    #[arg(long, default_value_t = 0)]
    delta_dims: usize,
    /// Select the tasks of one owner of this manifest (with --owner).
    #[arg(long)]
    manifest: Option<String>,
    /// Manifest owner: a client name, `client<k>`, or `server`.
    #[arg(long)]
    owner: Option<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum NormalizationChoice {
    MeanStd,
    MinMax,
    Identity,
}

#[derive(Clone, Copy, ValueEnum)]
enum ActionChoice {
    Absolute,
    Delta,
}

#[derive(Subcommand)]
enum Command {
    /// Run a whole federation in one process — every method side by side — and print
    /// closed-loop success per method and family, MiB per round and wall time.
    Simulate {
        /// Simulation config (TOML); default: the embedded built-in suite federation.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run directory (base, per-method rounds, server MoE checkpoints, report.json).
        #[arg(long, default_value = "runs/simulate")]
        out: PathBuf,
        /// Only these methods (comma-separated), overriding the config.
        #[arg(long)]
        methods: Option<String>,
        /// Override the number of rounds.
        #[arg(long)]
        rounds: Option<usize>,
        /// Use this base checkpoint directory instead of pretraining one.
        #[arg(long)]
        base: Option<PathBuf>,
        /// Train on this LeRobot dataset instead of the built-in suite (its `[dataset]`
        /// settings otherwise come from the config); pair it with --manifest.
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Task-silo manifest (embedded name or TOML file), overriding the config.
        #[arg(long)]
        manifest: Option<String>,
    },
    /// Communication and resource accounting per client and round.
    Comm {
        /// Model preset or TOML file.
        #[arg(long, default_value = "internvla-a1-3b")]
        model: String,
        /// centralized, fedavg, robofl (any MoSAIC variant), fedmoe, fedvla, or `all`.
        #[arg(long, default_value = "all")]
        method: String,
        /// E, server experts (= clients).
        #[arg(long, default_value_t = 8)]
        experts: usize,
        /// Experts per FedMoE client.
        #[arg(long, default_value_t = 4)]
        client_experts: usize,
        #[arg(long, default_value_t = 16)]
        rank: usize,
    },
    /// Convert a server MoE checkpoint into the global adapter and every client's
    /// personalized adapter, offline.
    Convert {
        /// A `server_moe.safetensors` written by `simulate` (or the server).
        #[arg(long)]
        moe: PathBuf,
        /// Output directory: `global/` and `client_<k>/`, each with adapter.safetensors.
        #[arg(long)]
        out: PathBuf,
        /// Rank r of the converted adapters (default: the experts' rank).
        #[arg(long)]
        rank: Option<usize>,
        /// Conversion weights.
        #[arg(long, value_enum, default_value = "pcea")]
        weights: WeightsChoice,
    },
    /// Pretrain a base model with every weight trainable on the built-in suite.
    Pretrain {
        /// Model preset (tiny, internvla-a1-3b) or TOML file.
        #[arg(long, default_value = "tiny")]
        model: String,
        /// Output checkpoint directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        data: DataArgs,
        #[command(flatten)]
        schedule: PretrainSteps,
        /// Action noise of the (weaker) pretraining corpus; 0 for clean demonstrations.
        #[arg(long, default_value_t = 0.6)]
        noise: f32,
    },
    /// Centralized adapter training on a frozen base.
    Train {
        #[arg(long, value_enum, default_value = "lora")]
        adapter: AdapterChoice,
        /// Base checkpoint directory (from `robofl pretrain`).
        #[arg(long)]
        base: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        data: DataArgs,
        #[command(flatten)]
        schedule: TrainSteps,
        /// LoRA rank r.
        #[arg(long, default_value_t = 16)]
        rank: usize,
        /// LoRA α (scale α / r).
        #[arg(long, default_value_t = 32.0)]
        alpha: f32,
        #[arg(long, default_value_t = 0.05)]
        dropout: f32,
    },
    /// Closed-loop success per task on held-out seeds.
    Eval {
        #[arg(long)]
        base: PathBuf,
        /// Adapter checkpoint to attach: a directory holding adapter.safetensors (from
        /// `robofl train`) or an adapter file (a simulation's deployment).
        #[arg(long)]
        adapter: Option<PathBuf>,
        #[arg(long, default_value = "all")]
        tasks: String,
        /// Evaluation episodes per task.
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Actions executed per predicted chunk.
        #[arg(long, default_value_t = 4)]
        execute: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// List the built-in task suite.
    Tasks,
    /// Create a federation's TLS credentials: a CA, the server's certificate and one
    /// certificate per client slot (its Common Name names the slot).
    Certs(network::CertsArgs),
    /// Run the server of a networked federation: the same round engine and strategy as
    /// `simulate`, its clients pulling rounds over gRPC with mutual TLS.
    Server(network::ServerArgs),
    /// Run one client of a networked federation against `robofl server`.
    Client(network::ClientArgs),
    /// Serve a checkpoint as an openpi-compatible policy server (websocket, msgpack with
    /// numpy arrays): `openpi_client.websocket_client_policy.WebsocketClientPolicy`
    /// connects to it unmodified.
    Serve {
        /// Base checkpoint directory.
        #[arg(long)]
        base: PathBuf,
        /// Adapter checkpoint (directory or adapter.safetensors).
        #[arg(long)]
        adapter: Option<PathBuf>,
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// 0 picks a free port (printed on the first line).
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Seed of each connection's flow-matching noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(clap::Args, Clone)]
struct PretrainSteps {
    #[arg(long, default_value_t = 1500)]
    steps: usize,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Peak learning rate; pretraining from scratch needs more than the paper's
    /// fine-tuning 1e-4.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(clap::Args, Clone)]
struct TrainSteps {
    #[arg(long, default_value_t = 600)]
    steps: usize,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 50)]
    warmup: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn select_tasks(suite: &TaskSuite, spec: &str) -> Result<Vec<TaskId>> {
    if spec == "all" {
        return Ok((0..suite.len()).collect());
    }
    let mut out = Vec::new();
    for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if let Some(f) = Family::ALL.iter().find(|f| f.name() == name) {
            out.extend(suite.family_tasks(*f));
        } else if let Some(t) = suite.find(name) {
            out.push(t);
        } else {
            bail!(
                "--tasks: '{name}' is neither a task nor a family of the built-in suite (see `robofl tasks`)"
            );
        }
    }
    out.sort();
    out.dedup();
    if out.is_empty() {
        bail!("--tasks selects no task");
    }
    Ok(out)
}

fn progress(steps: usize, label: &str) -> ProgressBar {
    let bar = ProgressBar::new(steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {prefix}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(label.to_string());
    bar
}

fn write_log(file: &Path, logs: &[StepLog]) -> Result<()> {
    let mut text = String::new();
    for l in logs {
        text.push_str(&serde_json::to_string(l)?);
        text.push('\n');
    }
    robofl_adapters::tensor_store::write_atomically(file, text.as_bytes())
        .with_context(|| format!("writing {}", file.display()))
}

/// A step schedule from the command line (pretraining and LoRA differ in defaults only).
struct Schedule {
    steps: usize,
    batch_size: usize,
    lr: f64,
    warmup: usize,
    seed: u64,
}

impl From<&PretrainSteps> for Schedule {
    fn from(s: &PretrainSteps) -> Self {
        Schedule { steps: s.steps, batch_size: s.batch_size, lr: s.lr, warmup: s.warmup, seed: s.seed }
    }
}

impl From<&TrainSteps> for Schedule {
    fn from(s: &TrainSteps) -> Self {
        Schedule { steps: s.steps, batch_size: s.batch_size, lr: s.lr, warmup: s.warmup, seed: s.seed }
    }
}

/// Demonstrations from the built-in suite or a LeRobot dataset, and (for a dataset) the
/// I/O contract a policy trained on them is served under.
fn training_data(
    suite: &TaskSuite,
    data: &DataArgs,
    config: &ModelConfig,
    seed: u64,
    noise: f32,
) -> Result<(Vec<robofl_data::Demonstration>, Option<robofl_data::io::PolicyIo>)> {
    let owner_tasks = match (&data.manifest, &data.owner) {
        (Some(m), Some(owner)) => {
            let manifest = robofl_data::Manifest::load(m)?;
            let tasks = if owner == "server" {
                manifest.server.tasks.clone()
            } else {
                let k = (0..manifest.num_clients())
                    .find(|&k| manifest.client_name(k) == *owner || format!("client{k}") == *owner)
                    .with_context(|| format!("manifest '{m}' has no owner '{owner}'"))?;
                manifest.clients[k].tasks.clone()
            };
            Some(tasks)
        }
        (None, None) => None,
        _ => bail!("--manifest and --owner go together"),
    };
    let Some(path) = &data.dataset else {
        config.frame_spec()?;
        let tasks = match owner_tasks {
            Some(names) => select_tasks(suite, &names.join(","))?,
            None => select_tasks(suite, &data.tasks)?,
        };
        return Ok((collect_demonstrations(suite, &tasks, data.episodes, seed, noise), None));
    };
    use robofl_data::io::{ActionMode, Normalization};
    let dataset = robofl_lerobot::DatasetConfig {
        path: path.display().to_string(),
        views: data
            .views
            .as_deref()
            .map(|v| v.split(',').map(|s| s.trim().to_string()).collect())
            .unwrap_or_default(),
        state: data.state.clone(),
        action: data.action.clone(),
        normalization: match data.normalization {
            NormalizationChoice::MeanStd => Normalization::MeanStd,
            NormalizationChoice::MinMax => Normalization::MinMax,
            NormalizationChoice::Identity => Normalization::Identity,
        },
        actions: match data.actions {
            ActionChoice::Absolute => ActionMode::Absolute,
            ActionChoice::Delta => ActionMode::Delta,
        },
        delta_dims: data.delta_dims,
    };
    let tasks: Option<Vec<String>> = owner_tasks.or_else(|| {
        (data.tasks != "all").then(|| data.tasks.split(',').map(|s| s.trim().to_string()).collect())
    });
    // Views are slots of the model; the dataset fills them by feature key.
    let spec = config.frame_spec_for_dataset();
    let loaded = robofl_lerobot::load_demonstrations(&dataset, &spec, tasks.as_deref())?;
    if loaded.io.state_dim > config.state_dim || loaded.io.action_dim > config.action_dim {
        bail!(
            "{}: state width {} / action width {} exceed the model's {} / {}",
            path.display(),
            loaded.io.state_dim,
            loaded.io.action_dim,
            config.state_dim,
            config.action_dim
        );
    }
    Ok((loaded.demonstrations, Some(loaded.io)))
}

fn run_training(
    model: WorldActionModel,
    demos: &[robofl_data::Demonstration],
    schedule: Schedule,
    label: &str,
) -> Result<(WorldActionModel, AdamW, Vec<StepLog>)> {
    let optim = OptimConfig {
        lr: schedule.lr,
        warmup_steps: schedule.warmup,
        decay_steps: schedule.steps,
        ..OptimConfig::default()
    };
    let train = TrainConfig { steps: schedule.steps, batch_size: schedule.batch_size, seed: schedule.seed };
    let bar = progress(train.steps, label);
    let out = trainer::fit(model, demos, optim, &train, |l| {
        bar.inc(1);
        bar.set_prefix(format!("loss {:.4} action {:.4}", l.loss, l.action_loss));
    })?;
    bar.finish();
    Ok(out)
}

fn print_results(title: &str, results: &[TaskResult]) {
    println!("\n{title}");
    println!("{:<22} {:<11} {:>8}", "task", "family", "success");
    for r in results {
        println!("{:<22} {:<11} {:>7.1}%", r.task, r.family, 100.0 * r.rate());
    }
    let mut families: Vec<&str> = results.iter().map(|r| r.family.as_str()).collect();
    families.dedup();
    for f in families {
        let rs: Vec<TaskResult> = results.iter().filter(|r| r.family == f).cloned().collect();
        println!("{:<22} {:<11} {:>7.1}%", format!("mean ({f})"), "", 100.0 * policy::mean_success(&rs));
    }
    println!("{:<22} {:<11} {:>7.1}%", "mean (all)", "", 100.0 * policy::mean_success(results));
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        let mut msg = e.to_string();
        for cause in e.chain().skip(1) {
            // thiserror's transparent and `{0}` wrappers repeat their source's text.
            let cause = cause.to_string();
            if !msg.contains(&cause) {
                msg.push_str(": ");
                msg.push_str(&cause);
            }
        }
        eprintln!("robofl: {msg}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    let suite = TaskSuite::builtin();
    let device = robofl_model::default_device();
    match cli.command {
        Command::Simulate { config, out, methods, rounds, base, dataset, manifest } => {
            simulate(config, out, methods, rounds, base, dataset, manifest)?
        }
        Command::Comm { model, method, experts, client_experts, rank } => {
            comm(&model, &method, experts, client_experts, rank)?
        }
        Command::Convert { moe, out, rank, weights } => convert(&moe, &out, rank, weights)?,
        Command::Certs(args) => network::certs(args)?,
        Command::Server(args) => network::server(args)?,
        Command::Client(args) => network::client(args)?,
        Command::Serve { base, adapter, host, port, seed } => {
            let policy = robofl_serve::ServedPolicy::load(&base, adapter.as_deref(), &device)?;
            let listener = std::net::TcpListener::bind((host.as_str(), port))
                .with_context(|| format!("binding {host}:{port}"))?;
            let io = &policy.io;
            println!("listening on ws://{}", listener.local_addr()?);
            println!(
                "model '{}' from {}; images {:?} at {}x{}, state '{}' ({}), actions {} x {}",
                policy.model.config.name,
                policy.checkpoint,
                io.image_keys.iter().flatten().collect::<Vec<_>>(),
                io.image_size,
                io.image_size,
                io.state_key,
                io.state_dim,
                policy.model.config.chunk_size,
                io.action_dim
            );
            std::io::stdout().flush()?;
            let config = robofl_serve::ServerConfig { seed, ..Default::default() };
            robofl_serve::serve(listener, policy, config, |line| eprintln!("{line}"))?;
        }
        Command::Tasks => {
            println!("{:<4} {:<18} {:<11} instruction", "id", "task", "family");
            for (i, t) in suite.tasks.iter().enumerate() {
                println!("{:<4} {:<18} {:<11} {}", i, t.name, t.family.name(), t.instruction);
            }
        }
        Command::Pretrain { model, out, data, schedule, noise } => {
            let config = ModelConfig::load(&model)?;
            let (demos, io) = training_data(&suite, &data, &config, schedule.seed ^ 0x9e37, noise)?;
            let frames: usize = demos.iter().map(|d| d.len()).sum();
            println!(
                "pretraining '{}' on {} demonstrations ({frames} frames), action noise {noise}",
                config.name,
                demos.len()
            );
            let started = Instant::now();
            let model =
                WorldActionModel::new(&config, &AdapterKind::None, schedule.seed, &device.clone().autodiff())
                    .with_scope(TrainScope::Full);
            let (model, opt, logs) = run_training(model, &demos, (&schedule).into(), "pretrain")?;
            checkpoint::save_base(&out.join(BASE_FILE), &model)?;
            robofl_federation::simulate::write_policy_io(&out, io.as_ref())?;
            opt.save(&out.join(OPTIMIZER_FILE))?;
            write_log(&out.join("train_log.jsonl"), &logs)?;
            println!("saved {} in {:.1}s", out.join(BASE_FILE).display(), started.elapsed().as_secs_f64());
        }
        Command::Train { adapter: AdapterChoice::Lora, base, out, data, schedule, rank, alpha, dropout } => {
            let base_model = checkpoint::load_base(&base.join(BASE_FILE), &device.clone().autodiff())?;
            let (demos, io) = training_data(&suite, &data, &base_model.config, schedule.seed ^ 0x1a2b, 0.0)?;
            let kind = AdapterKind::Lora(LoraConfig { rank, alpha, dropout });
            let model =
                base_model.with_adapters(&kind, schedule.seed).with_scope(TrainScope::AdaptersAndHead);
            let started = Instant::now();
            let (model, opt, logs) = run_training(model, &demos, (&schedule).into(), "lora")?;
            checkpoint::save_adapter(&out.join(ADAPTER_FILE), &model, &kind)?;
            robofl_federation::simulate::write_policy_io(&out, io.as_ref())?;
            opt.save(&out.join(OPTIMIZER_FILE))?;
            write_log(&out.join("train_log.jsonl"), &logs)?;
            println!("saved {} in {:.1}s", out.join(ADAPTER_FILE).display(), started.elapsed().as_secs_f64());
        }
        Command::Eval { base, adapter, tasks, episodes, execute, seed } => {
            let mut model = checkpoint::load_base(&base.join(BASE_FILE), &device)?;
            let mut title = format!("closed-loop success, base {}", base.display());
            if let Some(dir) = &adapter {
                let file = if dir.is_dir() { dir.join(ADAPTER_FILE) } else { dir.clone() };
                model = checkpoint::load_adapter(&file, model)?.0;
                title.push_str(&format!(" + adapter {}", dir.display()));
            }
            let model = burn::module::Module::valid(&model);
            let tasks = select_tasks(&suite, &tasks)?;
            let spec = model.config.frame_spec()?;
            let batcher = Batcher::new(&model.config, ACTION_DIM);
            let started = Instant::now();
            let results = policy::evaluate(
                &model,
                &batcher,
                &spec,
                &suite,
                &tasks,
                &EvalConfig { episodes, execute, seed },
            );
            print_results(&title, &results);
            println!("({} episodes per task, {:.1}s)", episodes, started.elapsed().as_secs_f64());
            std::io::stdout().flush()?;
        }
    }
    Ok(())
}

fn simulate(
    config: Option<PathBuf>,
    out: PathBuf,
    methods: Option<String>,
    rounds: Option<usize>,
    base: Option<PathBuf>,
    dataset: Option<PathBuf>,
    manifest: Option<String>,
) -> Result<()> {
    use robofl_federation::simulate::{self, Progress, SimulateConfig};
    let mut config = match &config {
        Some(file) => SimulateConfig::load(file)?,
        None => SimulateConfig::embedded_default(),
    };
    if let Some(m) = methods {
        config.methods = m.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
        let text = toml::to_string(&config)?;
        config = SimulateConfig::parse(&text, "--methods")?;
    }
    if let Some(r) = rounds {
        config.rounds = r;
    }
    if let Some(b) = base {
        config.base.checkpoint = b.display().to_string();
    }
    if let Some(d) = dataset {
        let mut section = config.dataset.take().unwrap_or_default();
        section.path = d.display().to_string();
        config.dataset = Some(section);
    }
    if let Some(m) = manifest {
        config.manifest = m;
    }
    let started = Instant::now();
    let report = simulate::simulate(&config, &out, |p| match p {
        Progress::Stage(s) => eprintln!("[{:>6.1}s] {s}", started.elapsed().as_secs_f64()),
        Progress::Round { method, record } => {
            let clients: Vec<String> =
                record.client_metrics.iter().map(|(k, m)| format!("{k}:{:.3}", m.mean_action_loss)).collect();
            let terms: Vec<String> = record.server_terms.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
            eprintln!(
                "[{:>6.1}s] {method} round {}: client action loss {} | server loss {:.4} {} | {:.1}s{}",
                started.elapsed().as_secs_f64(),
                record.round,
                clients.join(" "),
                record.server_mean_loss,
                terms.join(" "),
                record.seconds,
                if record.failures.is_empty() {
                    String::new()
                } else {
                    format!(" | {} failed", record.failures.len())
                }
            );
        }
    })?;
    let table = results_table(&config, &report);
    print!("{table}");
    let file = out.join("results.txt");
    robofl_adapters::tensor_store::write_atomically(&file, table.as_bytes())
        .with_context(|| format!("writing {}", file.display()))?;
    println!("report: {} (table: {})", out.join("report.json").display(), file.display());
    Ok(())
}

/// The results table `robofl simulate` prints and keeps as `results.txt`.
fn results_table(
    config: &robofl_federation::simulate::SimulateConfig,
    report: &robofl_federation::simulate::SimulationReport,
) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let families: Vec<String> = report.base.per_family.keys().cloned().collect();
    let error_metric = report.base.metric != "success";
    match &config.dataset {
        Some(d) if error_metric => writeln!(
            out,
            "\nheld-out action error (MSE, normalized units; lower is better) on {} ({} held-out episodes per task, manifest '{}', columns are owners)",
            d.path, config.eval_holdout_episodes, config.manifest
        ),
        _ => writeln!(
            out,
            "\nclosed-loop success on the built-in suite ({} episodes per task, manifest '{}')",
            config.eval_episodes, config.manifest
        ),
    }
    .expect("writing to a String");
    let cell = |v: f64| if error_metric { format!("{v:.4}") } else { format!("{:.1}%", 100.0 * v) };
    let mut header = format!("{:<18} {:>8}", "method", "overall");
    for f in &families {
        header.push_str(&format!(" {:>10}", f));
    }
    header.push_str(&format!(" {:>12} {:>12} {:>9}", "MiB/round", "client params", "wall s"));
    out.push_str(&header);
    out.push('\n');
    for r in std::iter::once(&report.base).chain(&report.methods) {
        let mut line = format!("{:<18} {:>8}", r.method, cell(r.overall));
        for f in &families {
            line.push_str(&format!(" {:>10}", cell(r.per_family.get(f).copied().unwrap_or(0.0))));
        }
        line.push_str(&format!(
            " {:>12.3} {:>12} {:>9.1}",
            r.mib_per_round, r.trainable_client_params, r.train_seconds
        ));
        out.push_str(&line);
        out.push('\n');
    }
    if let Some(rss) = report.peak_rss_mib {
        out.push_str(&format!("peak resident memory of the whole simulation: {rss:.0} MiB\n"));
    }
    out
}

fn comm(model: &str, method: &str, experts: usize, client_experts: usize, rank: usize) -> Result<()> {
    use robofl_federation::comm::{resources, CommMethod};
    let config = ModelConfig::load(model)?;
    let lora = LoraConfig { rank, alpha: 2.0 * rank as f32, dropout: 0.05 };
    let methods: Vec<(String, CommMethod)> = if method == "all" {
        ["centralized", "fedavg", "robofl", "fedmoe", "fedvla"]
            .iter()
            .map(|m| (m.to_string(), CommMethod::parse(m).unwrap()))
            .collect()
    } else {
        match CommMethod::parse(method) {
            Some(m) => vec![(method.to_string(), m)],
            None => bail!(
                "--method: unknown method '{method}' (centralized, fedavg, robofl, fedmoe, fedvla, all)"
            ),
        }
    };
    println!(
        "model '{}' ({} frozen base parameters), LoRA r = {rank} on {} adapted modules, E = {experts}, FedMoE E_c = {client_experts}",
        config.name,
        config.base_params(),
        config.adapted_modules().len()
    );
    println!(
        "{:<12} {:>16} {:>12} {:>14} {:>16} {:>16}",
        "method", "client params", "M params", "MiB/round", "client mem MiB", "server mem MiB"
    );
    for (name, m) in methods {
        let r = resources(&config, m, &lora, experts, client_experts);
        println!(
            "{:<12} {:>16} {:>12.2} {:>14.2} {:>16.0} {:>16.0}",
            name,
            r.trainable_client_params,
            r.trainable_client_params as f64 / 1e6,
            r.mib_per_round,
            r.client_memory_mib,
            r.server_memory_mib
        );
    }
    println!("MiB/round = (up + down) × fp32; memory = fp32 base + 16 bytes per trainable parameter, activations excluded");
    Ok(())
}

fn convert(moe: &Path, out: &Path, rank: Option<usize>, weights: WeightsChoice) -> Result<()> {
    use robofl_adapters::pcea::pcea_weights;
    use robofl_federation::conversion::{convert_experts, ConversionWeights};
    use robofl_federation::moe_checkpoint::MoeCheckpoint;
    let ckpt = MoeCheckpoint::load(moe)?;
    let AdapterKind::Experts { lora, .. } = &ckpt.adapter_kind else {
        bail!("{}: not an expert-bank checkpoint", moe.display());
    };
    let rank = rank.unwrap_or(lora.rank);
    let conversion = match weights {
        WeightsChoice::Uniform => ConversionWeights::Uniform,
        WeightsChoice::Pcea => match &ckpt.evidence {
            Some(ev) => ConversionWeights::Pcea(pcea_weights(ev).with_context(|| moe.display().to_string())?),
            None => bail!(
                "{}: metadata 'evidence' is empty (the round ran without PCEA); use --weights uniform",
                moe.display()
            ),
        },
    };
    let (experts_only, head) = ckpt.split();
    let (global, personalized) = convert_experts(&experts_only, lora.scale() as f64, rank, &conversion)?;
    // Converted factors of rank r keep the experts' γ = α / r_expert: scale α with the rank.
    let kind = AdapterKind::Lora(LoraConfig {
        rank,
        alpha: lora.alpha * rank as f32 / lora.rank as f32,
        dropout: lora.dropout,
    });
    let write = |dir: PathBuf, adapter: &robofl_adapters::TensorMap| -> Result<()> {
        std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
        let all = robofl_adapters::tensor_store::merged(adapter, &head);
        checkpoint::save_adapter_tensors(&dir.join(ADAPTER_FILE), &all, &kind, &ckpt.model_config)?;
        println!("wrote {}", dir.join(ADAPTER_FILE).display());
        Ok(())
    };
    write(out.join("global"), &global)?;
    for (k, personal) in personalized.iter().enumerate() {
        write(out.join(format!("client_{k}")), personal)?;
    }
    println!(
        "converted {} (method {}, round {}) with {} weights at rank {rank}",
        moe.display(),
        ckpt.method,
        ckpt.round,
        if weights == WeightsChoice::Pcea { "PCEA" } else { "uniform" }
    );
    Ok(())
}
