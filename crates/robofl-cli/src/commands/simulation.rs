//! `robofl simulate`: every configured method side by side, one results table.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use robofl_run::{Progress, RunConfig, SimulationReport};

/// Run a whole federation in one process — every method side by side — and print
/// closed-loop success per method and family, MiB per round and wall time.
#[derive(clap::Args)]
pub struct SimulateArgs {
    /// Run config (TOML); default: the embedded built-in suite federation.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory (base, per-method rounds, server MoE checkpoints, report.json).
    #[arg(long, default_value = "runs/simulate")]
    out: PathBuf,
    /// Only these methods (comma-separated; `robofl` names mosaic-fard-pcea), overriding
    /// the config.
    #[arg(long)]
    methods: Option<String>,
    /// Override the number of rounds.
    #[arg(long, value_parser = super::flags::at_least_one)]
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
}

pub fn simulate(args: SimulateArgs) -> Result<()> {
    let mut config = RunConfig::load_or_default(args.config.as_ref())?;
    if let Some(m) = &args.methods {
        config.methods = super::flags::methods(m)?;
    }
    if let Some(r) = args.rounds {
        config.rounds = r;
    }
    // Paths given on the command line are recorded absolute in the run's config.json, so
    // that `robofl probe` and a resumed run find them from any working directory.
    if let Some(b) = &args.base {
        config.base.checkpoint = absolute(b, "--base")?;
    }
    if let Some(d) = &args.dataset {
        let mut section = config.dataset.take().unwrap_or_default();
        section.path = absolute(d, "--dataset")?;
        config.dataset = Some(section);
    }
    if let Some(m) = args.manifest {
        // An embedded manifest is a name, not a path: only an existing file is made absolute.
        config.manifest = if Path::new(&m).is_file() { absolute(Path::new(&m), "--manifest")? } else { m };
    }
    let config = config.recheck("the command line")?;
    let out = args.out;
    let started = Instant::now();
    let report = robofl_run::simulate(&config, &out, |p| match p {
        Progress::Stage(s) => eprintln!("[{:>6.1}s] {s}", started.elapsed().as_secs_f64()),
        Progress::Resumed { method, round } => {
            eprintln!("[{:>6.1}s] {method}: resuming after round {round}", started.elapsed().as_secs_f64())
        }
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
    robofl_data::atomic_file::write_atomically(&file, table.as_bytes())
        .with_context(|| format!("writing {}", file.display()))?;
    println!("report: {} (table: {})", out.join("report.json").display(), file.display());
    Ok(())
}

/// The results table `robofl simulate` prints and keeps as `results.txt`.
fn results_table(config: &RunConfig, report: &SimulationReport) -> String {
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

/// `path` made absolute against the working directory (not resolving links: the run
/// records the path the user named); an empty one stays empty, as the config reads it.
fn absolute(path: &Path, flag: &str) -> Result<String> {
    if path.as_os_str().is_empty() {
        return Ok(String::new());
    }
    let absolute = std::path::absolute(path)
        .with_context(|| format!("{flag}: {} cannot be made absolute", path.display()))?;
    Ok(absolute.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_line_paths_are_recorded_absolute() {
        let cwd = std::env::current_dir().unwrap();
        assert_eq!(
            absolute(Path::new("data/train"), "--dataset").unwrap(),
            cwd.join("data/train").display().to_string()
        );
        assert_eq!(absolute(Path::new("/srv/base"), "--base").unwrap(), "/srv/base");
        assert_eq!(absolute(Path::new(""), "--base").unwrap(), "");
    }
}
