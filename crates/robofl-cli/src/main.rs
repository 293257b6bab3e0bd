//! `robofl`: federated expert assembly of world-action models.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use robofl_adapters::{AdapterKind, LoraConfig};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{Family, TaskId, TaskSuite, ACTION_DIM};
use robofl_model::batch::Batcher;
use robofl_model::checkpoint::{self, ADAPTER_FILE, BASE_FILE, OPTIMIZER_FILE};
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::policy::{self, EvalConfig, TaskResult};
use robofl_model::trainer::{self, FrameLoader, StepLog, TrainConfig};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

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

#[derive(clap::Args, Clone)]
struct DataArgs {
    /// Tasks: `all`, or a comma-separated list of task names and family names
    /// (reach, press, push, pick-place).
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Demonstrations recorded per task.
    #[arg(long, default_value_t = 24)]
    episodes: usize,
}

#[derive(Subcommand)]
enum Command {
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
        /// Adapter checkpoint directory to attach (from `robofl train`).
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

fn run_training(
    model: WorldActionModel,
    demos: &[robofl_data::Demonstration],
    optim: OptimConfig,
    train: TrainConfig,
    label: &str,
) -> Result<(WorldActionModel, AdamW, Vec<StepLog>)> {
    let spec = model.config.frame_spec()?;
    let batcher = Batcher::new(&model.config, ACTION_DIM);
    let mut loader = FrameLoader::new(demos, spec, train.seed);
    let mut opt = AdamW::new(optim);
    let bar = progress(train.steps, label);
    let (model, logs) = trainer::train(model, &mut loader, &batcher, &mut opt, &train, |l| {
        bar.inc(1);
        bar.set_prefix(format!("loss {:.4} action {:.4}", l.loss, l.action_loss));
    });
    bar.finish();
    Ok((model, opt, logs))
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
            msg.push_str(": ");
            msg.push_str(&cause.to_string());
        }
        eprintln!("robofl: {msg}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    let suite = TaskSuite::builtin();
    let device = Device::flex();
    match cli.command {
        Command::Tasks => {
            println!("{:<4} {:<18} {:<11} instruction", "id", "task", "family");
            for (i, t) in suite.tasks.iter().enumerate() {
                println!("{:<4} {:<18} {:<11} {}", i, t.name, t.family.name(), t.instruction);
            }
        }
        Command::Pretrain { model, out, data, schedule, noise } => {
            let config = ModelConfig::load(&model)?;
            config.frame_spec()?;
            let tasks = select_tasks(&suite, &data.tasks)?;
            let demos = collect_demonstrations(&suite, &tasks, data.episodes, schedule.seed ^ 0x9e37, noise);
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
            let optim = OptimConfig {
                lr: schedule.lr,
                warmup_steps: schedule.warmup,
                decay_steps: schedule.steps,
                ..OptimConfig::default()
            };
            let train =
                TrainConfig { steps: schedule.steps, batch_size: schedule.batch_size, seed: schedule.seed };
            let (model, opt, logs) = run_training(model, &demos, optim, train, "pretrain")?;
            checkpoint::save_base(&out.join(BASE_FILE), &model)?;
            opt.save(&out.join(OPTIMIZER_FILE))?;
            write_log(&out.join("train_log.jsonl"), &logs)?;
            println!("saved {} in {:.1}s", out.join(BASE_FILE).display(), started.elapsed().as_secs_f64());
        }
        Command::Train { adapter: AdapterChoice::Lora, base, out, data, schedule, rank, alpha, dropout } => {
            let base_model = checkpoint::load_base(&base.join(BASE_FILE), &device.clone().autodiff())?;
            let tasks = select_tasks(&suite, &data.tasks)?;
            let demos = collect_demonstrations(&suite, &tasks, data.episodes, schedule.seed ^ 0x1a2b, 0.0);
            let kind = AdapterKind::Lora(LoraConfig { rank, alpha, dropout });
            let model =
                base_model.with_adapters(&kind, schedule.seed).with_scope(TrainScope::AdaptersAndHead);
            let started = Instant::now();
            let optim = OptimConfig {
                lr: schedule.lr,
                warmup_steps: schedule.warmup,
                decay_steps: schedule.steps,
                ..OptimConfig::default()
            };
            let train =
                TrainConfig { steps: schedule.steps, batch_size: schedule.batch_size, seed: schedule.seed };
            let (model, opt, logs) = run_training(model, &demos, optim, train, "lora")?;
            checkpoint::save_adapter(&out.join(ADAPTER_FILE), &model, &kind)?;
            opt.save(&out.join(OPTIMIZER_FILE))?;
            write_log(&out.join("train_log.jsonl"), &logs)?;
            println!("saved {} in {:.1}s", out.join(ADAPTER_FILE).display(), started.elapsed().as_secs_f64());
        }
        Command::Eval { base, adapter, tasks, episodes, execute, seed } => {
            let mut model = checkpoint::load_base(&base.join(BASE_FILE), &device)?;
            let mut title = format!("closed-loop success, base {}", base.display());
            if let Some(dir) = &adapter {
                model = checkpoint::load_adapter(&dir.join(ADAPTER_FILE), model)?.0;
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
