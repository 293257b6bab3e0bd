//! [`simulate`]: every configured method side by side on one corpus, each from the same
//! frozen base, each federation over the in-memory transport, then what each deploys
//! evaluated. A run directory that already holds part of a run is resumed.

use std::path::Path;
use std::time::Instant;

use burn::module::Module;
use robofl_adapters::init::derive_seed;
use robofl_data::Demonstration;
use robofl_federation::centralized::train_centralized;
use robofl_federation::comm::resources;
use robofl_federation::engine::{InMemoryTransport, RoundRecord};
use robofl_federation::method::Method;
use serde::{Deserialize, Serialize};

use crate::evaluation::{evaluate_deployment, summarize, MethodResult};
use crate::federation::run_federation;
use crate::run_dir::{claim_run_dir, read_json, write_json};
use crate::{FederationParts, RunConfig, RunError};

/// What `robofl simulate` reports (`<run>/report.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SimulationReport {
    pub config: RunConfig,
    pub base: MethodResult,
    pub methods: Vec<MethodResult>,
    pub peak_rss_mib: Option<f64>,
}

/// Progress events for the command line.
pub enum Progress<'a> {
    Stage(String),
    /// A method continues after its last committed round.
    Resumed {
        method: Method,
        round: usize,
    },
    Round {
        method: Method,
        record: &'a RoundRecord,
    },
}

/// Run every configured method; artifacts go under `run_dir`. A run directory that
/// already holds part of a run with the same config is resumed: the base checkpoint and
/// its evaluation are reused, finished methods are read back from their `result.json`,
/// and a method interrupted mid-federation continues after its last finished round.
pub fn simulate(
    config: &RunConfig,
    run_dir: &Path,
    mut progress: impl FnMut(Progress),
) -> Result<SimulationReport, RunError> {
    crate::parts::check_config(config)?;
    let parts = FederationParts::open(config, run_dir, || claim_run_dir(config, run_dir), &mut progress)?;
    let eval_base = parts.base.clone().valid();
    let base_result_file = run_dir.join("base").join("result.json");
    let base_result = match read_json::<MethodResult>(&base_result_file)? {
        Some(r) => r,
        None => {
            progress(Progress::Stage("base: evaluating".into()));
            let r = summarize(
                "base",
                evaluate_deployment(&eval_base, None, &parts.silos, &parts.corpus, config)?,
            );
            write_json(&base_result_file, &r)?;
            r
        }
    };
    let mut results = Vec::new();
    for &method in &config.methods {
        let method_dir = run_dir.join(method.name());
        let result_file = method_dir.join("result.json");
        if let Some(done) = read_json::<MethodResult>(&result_file)? {
            progress(Progress::Stage(format!(
                "{method}: finished earlier, read from {}",
                result_file.display()
            )));
            results.push(done);
            continue;
        }
        progress(Progress::Stage(format!("{method}: training")));
        let (deployment, rounds, train_seconds) = if method == Method::Centralized {
            let started = Instant::now();
            let deployment = centralized(&parts, config)?;
            parts.save_deployment(&method_dir, &deployment)?;
            (deployment, Vec::new(), started.elapsed().as_secs_f64())
        } else {
            let mut transport = InMemoryTransport::new(parts.all_clients(method)?);
            let outcome =
                run_federation(&parts, method, &mut transport, &method_dir, &mut progress, |_, _| Ok(()))?;
            (outcome.deployment, outcome.records, outcome.train_seconds)
        };
        progress(Progress::Stage(format!("{method}: evaluating")));
        let mut result = summarize(
            method.name(),
            evaluate_deployment(&eval_base, Some(&deployment), &parts.silos, &parts.corpus, config)?,
        );
        let res = resources(&parts.base.config, method, &config.lora, parts.experts, parts.client_experts);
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

/// Centralized LoRA on every silo's data pooled, for as many steps as the federation
/// spends in all (every client's local steps and the server's, every round).
fn centralized(
    parts: &FederationParts,
    config: &RunConfig,
) -> Result<robofl_federation::strategy::Deployment, RunError> {
    let mut pooled: Vec<Demonstration> = parts.client_demos.iter().flat_map(|d| d.iter().cloned()).collect();
    pooled.extend(parts.server_demos.iter().cloned());
    let steps = config.rounds * (parts.clients() * config.local_steps + config.server_steps);
    let (deployment, _) = train_centralized(
        &parts.base,
        config.lora.clone(),
        pooled.into(),
        config.optim(steps),
        steps,
        config.client_batch_size,
        derive_seed(config.seed, Method::Centralized.name()),
    )?;
    Ok(deployment)
}

/// The process's peak resident set (Linux `VmHWM`).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
