//! The run directory: what a run leaves on disk, written so that a crash at any point
//! leaves it resumable (every file whole or absent, round state committed before the
//! round's log line).
//!
//! ```text
//! <run>/config.json                      the config the run was started with
//! <run>/base/                            base.safetensors (+ result.json, policy_io.json)
//! <run>/<method>/rounds.jsonl            one RoundRecord per finished round
//! <run>/<method>/round_XXX/server_moe.safetensors   MoSAIC's server MoE, before conversion
//! <run>/<method>/state/latest.json       the last round whose state is complete
//! <run>/<method>/state/round_XXX/        strategy.safetensors, client_K.safetensors
//! <run>/<method>/deployment/             server.safetensors, client_K.safetensors
//! <run>/<method>/result.json, <run>/report.json
//! ```

use std::path::{Path, PathBuf};

use robofl_adapters::tensor_store;
use robofl_data::atomic_file::write_atomically;
use robofl_federation::client::Client;
use robofl_federation::engine::RoundRecord;
use robofl_federation::moe_checkpoint::{MoeCheckpoint, MOE_FILE};
use robofl_federation::state::StateBlob;
use robofl_federation::strategy::{ArtifactSink, DeployedAdapter, Deployment, FederationError, Strategy};
use robofl_model::checkpoint::save_adapter_tensors;
use robofl_model::ModelConfig;
use serde::{Deserialize, Serialize};

use crate::{RunConfig, RunError};

/// Writes each round's server MoE checkpoint to `<run>/<method>/round_XXX/`.
pub struct RunArtifacts {
    pub dir: PathBuf,
}

impl ArtifactSink for RunArtifacts {
    fn save_moe(&mut self, checkpoint: &MoeCheckpoint) -> Result<(), FederationError> {
        let dir = self.dir.join(format!("round_{:03}", checkpoint.round));
        std::fs::create_dir_all(&dir).map_err(|e| artifact_error(&dir, &e))?;
        let file = dir.join(MOE_FILE);
        checkpoint.save(&file).map_err(|e| artifact_error(&file, &e))
    }
}

fn artifact_error(file: &Path, e: &dyn std::fmt::Display) -> FederationError {
    FederationError::Artifact { file: file.to_path_buf(), message: e.to_string() }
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
        write_atomically(&self.file, self.text.as_bytes()).map_err(|e| artifact_error(&self.file, &e))
    }
}

pub fn write_json(file: &Path, value: &impl Serialize) -> Result<(), RunError> {
    let text = serde_json::to_string_pretty(value).expect("serializable");
    write_atomically(file, text.as_bytes()).map_err(|source| RunError::Io { file: file.into(), source })
}

/// `file` parsed, or `None` where it does not exist.
pub fn read_json<T: serde::de::DeserializeOwned>(file: &Path) -> Result<Option<T>, RunError> {
    match std::fs::read_to_string(file) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| RunError::Config {
            file: file.display().to_string(),
            message: format!("unreadable: {e}"),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(RunError::Io { file: file.into(), source }),
    }
}

/// Create `run_dir` for `config`, or check that an existing run there was started with the
/// same config (the method list aside), and record it in `config.json`.
pub fn claim_run_dir(config: &RunConfig, run_dir: &Path) -> Result<(), RunError> {
    crate::parts::check_config(config)?;
    std::fs::create_dir_all(run_dir).map_err(|source| RunError::Io { file: run_dir.into(), source })?;
    check_run_config(config, run_dir)?;
    write_json(&run_dir.join("config.json"), config)
}

/// The run directory's saved config must match `config` (the method list may differ:
/// each method's outcome depends only on its own name and the rest of the config).
fn check_run_config(config: &RunConfig, run_dir: &Path) -> Result<(), RunError> {
    let file = run_dir.join("config.json");
    let Ok(text) = std::fs::read_to_string(&file) else { return Ok(()) };
    let saved: RunConfig = serde_json::from_str(&text).map_err(|e| RunError::Config {
        file: file.display().to_string(),
        message: format!("unreadable saved config: {e}"),
    })?;
    let comparable = |c: &RunConfig| RunConfig { methods: Vec::new(), origin: String::new(), ..c.clone() };
    if comparable(&saved) != comparable(config) {
        return Err(RunError::Config {
            file: file.display().to_string(),
            message: "this run directory was started with a different config; resume it with the same \
                      config or choose another --out"
                .into(),
        });
    }
    Ok(())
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
    std::fs::create_dir_all(&dir).map_err(|e| artifact_error(&dir, &e))?;
    strategy.save_state().save(&dir.join("strategy.safetensors"))?;
    for c in clients {
        c.save_state().save(&dir.join(format!("client_{}.safetensors", c.id)))?;
    }
    let file = method_dir.join("state").join("latest.json");
    let text = serde_json::to_string(latest).expect("serializable");
    write_atomically(&file, text.as_bytes()).map_err(|e| artifact_error(&file, &e))?;
    for entry in std::fs::read_dir(method_dir.join("state")).map_err(|e| artifact_error(&dir, &e))?.flatten()
    {
        let path = entry.path();
        if path.is_dir() && path != dir {
            std::fs::remove_dir_all(&path).map_err(|e| artifact_error(&path, &e))?;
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
) -> Result<Option<LatestRound>, RunError> {
    let Some(latest) = read_json::<LatestRound>(&method_dir.join("state").join("latest.json"))? else {
        return Ok(None);
    };
    let dir = round_state_dir(method_dir, latest.round);
    let load = |file: PathBuf| StateBlob::load(&file).map_err(FederationError::from);
    strategy.restore_state(&load(dir.join("strategy.safetensors"))?)?;
    for c in clients.iter_mut() {
        let state = load(dir.join(format!("client_{}.safetensors", c.id)))?;
        c.restore_state(&state).map_err(FederationError::from)?;
    }
    Ok(Some(latest))
}

/// Write what each task owner deploys to `dir` (`server.safetensors`,
/// `client_K.safetensors`), in the adapter-checkpoint layout `robofl eval --adapter` reads.
pub fn save_deployment(dir: &Path, deployment: &Deployment, config: &ModelConfig) -> Result<(), RunError> {
    let save = |name: String, a: &DeployedAdapter| {
        save_adapter_tensors(&dir.join(name), &tensor_store::merged(&a.adapter, &a.head), &a.kind, config)
    };
    save("server.safetensors".into(), &deployment.server)?;
    for (k, a) in deployment.clients.iter().enumerate() {
        save(format!("client_{k}.safetensors"), a)?;
    }
    Ok(())
}
