//! Strategies are verbs, transport-blind (Flower's shape): a strategy configures a
//! round (one download per client), aggregates its uploads, and says what to deploy.

use std::path::PathBuf;

use robofl_adapters::pcea::PceaError;
use robofl_adapters::{AdapterKind, HostTensor, TensorMap, TensorStoreError};
use robofl_model::trainer::StepLog;

use crate::client::ClientError;
use crate::conversion::ConversionError;
use crate::engine::PeerFailure;
use crate::learner::Learner;
use crate::messages::{ClientId, Download, Upload};
use crate::moe_checkpoint::MoeCheckpoint;
use crate::slot::SlotError;
use crate::state::{StateBlob, StateError};

#[derive(Debug, thiserror::Error)]
pub enum FederationError {
    #[error(transparent)]
    Slot(#[from] SlotError),
    #[error("global adapter conversion: {0}")]
    Conversion(#[from] ConversionError),
    #[error("PCEA: {0}")]
    Pcea(#[from] PceaError),
    #[error("server state: {0}")]
    Store(#[from] TensorStoreError),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("saved state: {0}")]
    State(#[from] StateError),
    #[error("model config: {0}")]
    Config(#[from] robofl_model::config::ConfigError),
    #[error("{file}: {message}")]
    Artifact { file: PathBuf, message: String },
    #[error("round {round}: {received} of {needed} required clients reported{}", why_not(failures))]
    TooFewParticipants { round: usize, received: usize, needed: usize, failures: Vec<PeerFailure> },
    #[error("{who}: {source}")]
    Training { who: String, source: robofl_model::trainer::NonFinite },
}

/// The reasons the missing clients gave, so the error names the real cause.
fn why_not(failures: &[PeerFailure]) -> String {
    let reasons: Vec<String> =
        failures.iter().map(|f| format!("client {}: {}", f.client, f.reason)).collect();
    if reasons.is_empty() {
        String::new()
    } else {
        format!(" ({})", reasons.join("; "))
    }
}

/// Where a strategy writes what a round produces (the server MoE checkpoint is saved
/// before conversion and redistribution).
pub trait ArtifactSink {
    fn save_moe(&mut self, checkpoint: &MoeCheckpoint) -> Result<(), FederationError>;
}

/// Keeps nothing (tests, dry runs).
pub struct NoArtifacts;

impl ArtifactSink for NoArtifacts {
    fn save_moe(&mut self, _: &MoeCheckpoint) -> Result<(), FederationError> {
        Ok(())
    }
}

/// One deployable adapter: what a client runs after the federation.
#[derive(Clone, Debug)]
pub struct DeployedAdapter {
    pub kind: AdapterKind,
    pub adapter: TensorMap,
    pub head: TensorMap,
}

/// The adapter each task owner evaluates with: client k's tasks use `clients[k]`, the
/// server's residual tasks use `server`; a method with one global model leaves
/// `clients` empty.
#[derive(Clone, Debug)]
pub struct Deployment {
    pub clients: Vec<DeployedAdapter>,
    pub server: DeployedAdapter,
}

impl Deployment {
    /// The adapter that evaluates the tasks of `owner` (`None`: the server group).
    pub fn for_owner(&self, owner: Option<ClientId>) -> &DeployedAdapter {
        owner.and_then(|k| self.clients.get(k)).unwrap_or(&self.server)
    }
}

/// What the server did in a round.
#[derive(Clone, Debug, Default)]
pub struct AggregateReport {
    pub server_logs: Vec<StepLog>,
    /// Free-form facts for the round log (conversion weights, slots installed, …).
    pub notes: Vec<(String, String)>,
}

/// `Send`: a strategy may run on another thread than the one that built it (the Python
/// package runs it with the GIL released).
pub trait Strategy: Send {
    fn name(&self) -> &str;
    /// The round's download for each of `clients`.
    fn configure_round(
        &mut self,
        round: usize,
        clients: &[ClientId],
    ) -> Result<Vec<Download>, FederationError>;
    /// Consume the uploads that arrived (validated by the engine: right round, one per
    /// client, known slots).
    fn aggregate(
        &mut self,
        round: usize,
        uploads: &[Upload],
        artifacts: &mut dyn ArtifactSink,
    ) -> Result<AggregateReport, FederationError>;
    fn deployment(&self) -> Deployment;
    /// Everything the strategy carries from one round to the next (server learner,
    /// aggregates, what it will send), so a run can resume after a finished round.
    fn save_state(&self) -> StateBlob;
    /// Continue from [`Strategy::save_state`]'s output of the same configuration.
    fn restore_state(&mut self, state: &StateBlob) -> Result<(), FederationError>;
}

/// The saved state's `strategy` entry must name `name`.
pub fn check_strategy_name(state: &StateBlob, name: &str) -> Result<(), FederationError> {
    let saved: String = state.json("strategy")?;
    if saved != name {
        return Err(state.error("strategy", format!("saved by '{saved}', not '{name}'")).into());
    }
    Ok(())
}

/// The state of a strategy made of a server learner and named tensor maps.
pub fn server_state(name: &str, server: &Learner, maps: &[(&str, &TensorMap)]) -> StateBlob {
    let mut s = StateBlob::new();
    s.put_json("strategy", &name);
    server.save_state(&mut s, "server");
    for (prefix, map) in maps {
        s.put_tensors(prefix, map);
    }
    s
}

/// Restore [`server_state`]'s learner and return its maps named `prefixes` (each must be
/// present); on error nothing is restored.
pub fn restore_server_state<const N: usize>(
    state: &StateBlob,
    name: &str,
    server: &mut Learner,
    prefixes: [&str; N],
) -> Result<[TensorMap; N], FederationError> {
    check_strategy_name(state, name)?;
    let mut maps = Vec::with_capacity(N);
    for p in prefixes {
        maps.push(state.required_tensors(p)?);
    }
    server.restore_state(state, "server")?;
    Ok(maps.try_into().expect("one map per prefix"))
}

/// One download per client of the round: the same adapter kind and head for all, each
/// client's adapter (and, for client-side sub-MoEs, its expert ids) from `adapter_of`.
pub fn downloads_for(
    round: usize,
    clients: &[ClientId],
    kind: &AdapterKind,
    head: &TensorMap,
    mut adapter_of: impl FnMut(ClientId) -> (TensorMap, Option<Vec<usize>>),
) -> Vec<Download> {
    clients
        .iter()
        .map(|&client| {
            let (adapter, expert_ids) = adapter_of(client);
            Download { round, client, adapter_kind: kind.clone(), adapter, head: head.clone(), expert_ids }
        })
        .collect()
}

/// `Σ_i w_i T_i / Σ_i w_i` key by key over maps with identical keys and shapes.
pub fn weighted_average(maps: &[(&TensorMap, f64)]) -> TensorMap {
    let total: f64 = maps.iter().map(|(_, w)| w).sum();
    let mut out = TensorMap::new();
    let Some((first, _)) = maps.first() else { return out };
    for (key, t) in first.iter() {
        let mut acc = vec![0f64; t.data.len()];
        for (m, w) in maps {
            for (a, v) in acc.iter_mut().zip(&m[key].data) {
                *a += *v as f64 * w / total;
            }
        }
        out.insert(
            key.clone(),
            HostTensor::new(t.shape.clone(), acc.into_iter().map(|v| v as f32).collect()),
        );
    }
    out
}

/// The shared action head: uniform average of the uploads (paper, "Routed Expert
/// Integration" and appendix "Parameter exchange").
pub fn average_heads(uploads: &[Upload]) -> TensorMap {
    let maps: Vec<(&TensorMap, f64)> = uploads.iter().map(|u| (&u.head, 1.0)).collect();
    weighted_average(&maps)
}
