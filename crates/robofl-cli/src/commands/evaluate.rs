//! `robofl eval` and `robofl tasks`: the built-in suite, closed loop.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_model::batch::Batcher;
use robofl_model::checkpoint::{self, ADAPTER_FILE, BASE_FILE};
use robofl_model::policy::{self, EvalConfig, TaskResult};
use robofl_run::config::ActionFrames;

use super::{flags, select_tasks};

/// Closed-loop success per task on held-out seeds.
#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    base: PathBuf,
    /// Adapter checkpoint to attach: a directory holding adapter.safetensors (from
    /// `robofl train`) or an adapter file (a simulation's deployment).
    #[arg(long)]
    adapter: Option<PathBuf>,
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Evaluation episodes per task.
    #[arg(long, default_value_t = 10, value_parser = flags::episodes)]
    episodes: usize,
    /// Actions executed per predicted chunk (at most the model's chunk).
    #[arg(long, default_value_t = 4, value_parser = flags::at_least_one)]
    execute: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The robots the episodes run on: `table` (the suite's axes) or `per-family` (every
    /// family on its own robot, axes mirrored or turned, as a run with
    /// `action_frames = "per-family"`).
    #[arg(long, value_enum, default_value = "table")]
    action_frames: ActionFramesFlag,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum ActionFramesFlag {
    Table,
    PerFamily,
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let EvalArgs { base, adapter, tasks, episodes, execute, seed, action_frames } = args;
    let suite = match action_frames {
        ActionFramesFlag::Table => ActionFrames::Table,
        ActionFramesFlag::PerFamily => ActionFrames::PerFamily,
    }
    .builtin_suite();
    let device = robofl_model::default_device();
    let mut model = checkpoint::load_base(&base.join(BASE_FILE), &device)?;
    let mut title = format!("closed-loop success, base {}", base.display());
    if let Some(dir) = &adapter {
        let file = if dir.is_dir() { dir.join(ADAPTER_FILE) } else { dir.clone() };
        model = checkpoint::load_adapter(&file, model)?.0;
        title.push_str(&format!(" + adapter {}", dir.display()));
    }
    if execute > model.config.chunk_size {
        anyhow::bail!(
            "--execute {execute}: the model predicts chunks of {} actions",
            model.config.chunk_size
        );
    }
    let model = burn::module::Module::valid(&model);
    let tasks = select_tasks(&suite, &tasks)?;
    let spec = model.config.frame_spec()?;
    let batcher = Batcher::new(&model.config, ACTION_DIM);
    let started = Instant::now();
    let results =
        policy::evaluate(&model, &batcher, &spec, &suite, &tasks, &EvalConfig { episodes, execute, seed });
    print_results(&title, &results);
    println!("({} episodes per task, {:.1}s)", episodes, started.elapsed().as_secs_f64());
    std::io::stdout().flush()?;
    Ok(())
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

pub fn tasks() {
    let suite = TaskSuite::builtin();
    println!("{:<4} {:<18} {:<11} instruction", "id", "task", "family");
    for (i, t) in suite.tasks.iter().enumerate() {
        println!("{:<4} {:<18} {:<11} {}", i, t.name, t.family.name(), t.instruction);
    }
}
