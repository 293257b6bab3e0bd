//! `robofl pretrain` and `robofl train`: one model trained on one corpus, no federation.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressStyle};
use robofl_adapters::{AdapterKind, LoraConfig};
use robofl_data::frames::collect_demonstrations;
use robofl_data::io::{save_policy_io, ActionMode, Normalization, PolicyIo};
use robofl_data::suite::TaskSuite;
use robofl_data::Demonstration;
use robofl_model::checkpoint::{self, ADAPTER_FILE, BASE_FILE, OPTIMIZER_FILE};
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::trainer::{self, StepLog, TrainConfig};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

use super::{flags, select_tasks};

#[derive(clap::Args, Clone)]
pub struct DataArgs {
    /// Tasks: `all`, or a comma-separated list of task names (and, on the built-in suite,
    /// family names: reach, press, push, pick-place).
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Demonstrations recorded per task (built-in suite).
    #[arg(long, default_value_t = 24, value_parser = flags::episodes)]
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
    /// Video datasets: how far (seconds) the nearest video frame may lie from a frame's
    /// timestamp (lerobot's tolerance_s).
    #[arg(long, default_value_t = robofl_lerobot::views::DEFAULT_TOLERANCE_S, value_parser = super::flags::tolerance_seconds)]
    tolerance_s: f64,
    /// Bound (MiB) on the decoded, resized camera frames held for training.
    #[arg(long, default_value_t = 8192)]
    frame_memory_mib: usize,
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

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum AdapterChoice {
    Lora,
}

/// Pretrain a base model with every weight trainable on the built-in suite.
#[derive(clap::Args)]
pub struct PretrainArgs {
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
    #[arg(long, default_value_t = 0.6, value_parser = flags::non_negative_f32)]
    noise: f32,
}

/// Centralized adapter training on a frozen base.
#[derive(clap::Args)]
pub struct TrainArgs {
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
    /// LoRA rank r (at most the narrowest adapted module's width).
    #[arg(long, default_value_t = 16, value_parser = flags::at_least_one)]
    rank: usize,
    /// LoRA α (scale α / r).
    #[arg(long, default_value_t = 32.0, value_parser = flags::positive_f32)]
    alpha: f32,
    /// Dropout on the adapter's input, in [0, 1).
    #[arg(long, default_value_t = 0.05, value_parser = flags::dropout)]
    dropout: f32,
}

#[derive(clap::Args, Clone)]
struct PretrainSteps {
    #[arg(long, default_value_t = 1500, value_parser = flags::at_least_one)]
    steps: usize,
    #[arg(long, default_value_t = 32, value_parser = flags::batch_size)]
    batch_size: usize,
    /// Peak learning rate; pretraining from scratch needs more than the paper's
    /// fine-tuning 1e-4.
    #[arg(long, default_value_t = 1e-3, value_parser = flags::positive_f64)]
    lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(clap::Args, Clone)]
struct TrainSteps {
    #[arg(long, default_value_t = 600, value_parser = flags::at_least_one)]
    steps: usize,
    #[arg(long, default_value_t = 32, value_parser = flags::batch_size)]
    batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3, value_parser = flags::positive_f64)]
    lr: f64,
    #[arg(long, default_value_t = 50)]
    warmup: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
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

pub fn pretrain(args: PretrainArgs) -> Result<()> {
    let PretrainArgs { model, out, data, schedule, noise } = args;
    let device = robofl_model::default_device();
    let config = ModelConfig::load(&model)?;
    let (demos, io) = training_data(&data, &config, schedule.seed ^ 0x9e37, noise)?;
    let frames: usize = demos.iter().map(|d| d.len()).sum();
    println!(
        "pretraining '{}' on {} demonstrations ({frames} frames), action noise {noise}",
        config.name,
        demos.len()
    );
    let started = Instant::now();
    let model = WorldActionModel::new(&config, &AdapterKind::None, schedule.seed, &device.autodiff())
        .with_scope(TrainScope::Full);
    let (model, opt, logs) = run_training(model, &demos, (&schedule).into(), "pretrain")?;
    checkpoint::save_base(&out.join(BASE_FILE), &model)?;
    save_outputs(&out, io.as_ref(), &opt, &logs)?;
    println!("saved {} in {:.1}s", out.join(BASE_FILE).display(), started.elapsed().as_secs_f64());
    Ok(())
}

pub fn train(args: TrainArgs) -> Result<()> {
    let TrainArgs { adapter: AdapterChoice::Lora, base, out, data, schedule, rank, alpha, dropout } = args;
    let device = robofl_model::default_device();
    let base_model = checkpoint::load_base(&base.join(BASE_FILE), &device.autodiff())?;
    let (demos, io) = training_data(&data, &base_model.config, schedule.seed ^ 0x1a2b, 0.0)?;
    let lora = LoraConfig { rank, alpha, dropout };
    lora.check(base_model.config.narrowest_adapted_width())
        .map_err(|e| anyhow::anyhow!("--{e} of model '{}'", base_model.config.name))?;
    let kind = AdapterKind::Lora(lora);
    let model = base_model.with_adapters(&kind, schedule.seed).with_scope(TrainScope::AdaptersAndHead);
    let started = Instant::now();
    let (model, opt, logs) = run_training(model, &demos, (&schedule).into(), "lora")?;
    checkpoint::save_adapter(&out.join(ADAPTER_FILE), &model, &kind)?;
    save_outputs(&out, io.as_ref(), &opt, &logs)?;
    println!("saved {} in {:.1}s", out.join(ADAPTER_FILE).display(), started.elapsed().as_secs_f64());
    Ok(())
}

/// What lands beside a trained checkpoint: the data contract, the optimizer state and the
/// step log.
fn save_outputs(out: &Path, io: Option<&PolicyIo>, opt: &AdamW, logs: &[StepLog]) -> Result<()> {
    save_policy_io(out, io)?;
    opt.save(&out.join(OPTIMIZER_FILE))?;
    let file = out.join("train_log.jsonl");
    let mut text = String::new();
    for l in logs {
        text.push_str(&serde_json::to_string(l)?);
        text.push('\n');
    }
    robofl_data::atomic_file::write_atomically(&file, text.as_bytes())
        .with_context(|| format!("writing {}", file.display()))
}

/// Demonstrations from the built-in suite or a LeRobot dataset, and (for a dataset) the
/// I/O contract a policy trained on them is served under.
fn training_data(
    data: &DataArgs,
    config: &ModelConfig,
    seed: u64,
    noise: f32,
) -> Result<(Vec<Demonstration>, Option<PolicyIo>)> {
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
        let suite = TaskSuite::builtin();
        let tasks = match owner_tasks {
            Some(names) => select_tasks(&suite, &names.join(","))?,
            None => select_tasks(&suite, &data.tasks)?,
        };
        return Ok((collect_demonstrations(&suite, &tasks, data.episodes, seed, noise), None));
    };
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
        tolerance_s: data.tolerance_s,
        frame_memory_mib: data.frame_memory_mib,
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

fn progress_bar(steps: usize, label: &str) -> ProgressBar {
    let bar = ProgressBar::new(steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {prefix}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(label.to_string());
    bar
}

fn run_training(
    model: WorldActionModel,
    demos: &[Demonstration],
    schedule: Schedule,
    label: &str,
) -> Result<(WorldActionModel, AdamW, Vec<StepLog>)> {
    let optim = OptimConfig {
        lr: schedule.lr,
        warmup_steps: schedule.warmup,
        decay_steps: schedule.steps,
        ..OptimConfig::default()
    };
    let train = TrainConfig::new(schedule.steps, schedule.batch_size, schedule.seed);
    let bar = progress_bar(train.steps, label);
    let out = trainer::fit(model, demos, optim, &train, |l| {
        bar.inc(1);
        bar.set_prefix(format!("loss {:.4} action {:.4}", l.loss, l.action_loss));
    })?;
    bar.finish();
    Ok(out)
}
