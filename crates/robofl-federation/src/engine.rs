//! The round engine. It asks the strategy for downloads, moves them through a
//! [`Transport`], checks every upload against what was sent, and hands the accepted
//! ones to the strategy. The in-memory transport runs clients in this process; a network
//! transport can replace it without touching any strategy.

use std::collections::BTreeSet;
use std::time::Instant;

use robofl_adapters::TensorMap;
use serde::{Deserialize, Serialize};

use crate::client::Client;
use crate::messages::{mib, ClientId, ClientMetrics, Download, Upload};
use crate::rejection::UploadRejection;
use crate::strategy::{AggregateReport, ArtifactSink, FederationError, Strategy};

/// Why a client did not deliver an upload this round.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PeerFailure {
    pub client: ClientId,
    pub reason: String,
}

pub trait Transport {
    /// Deliver each download and collect the uploads (or failures) of the round.
    fn exchange(&mut self, downloads: &[Download]) -> Vec<Result<Upload, PeerFailure>>;

    /// Clients that live in this process (a simulation's): their state is committed
    /// and restored with the server's. Remote clients keep their own.
    fn local_clients(&self) -> &[Client] {
        &[]
    }

    fn local_clients_mut(&mut self) -> &mut [Client] {
        &mut []
    }
}

/// Every client in this process, run one after another.
pub struct InMemoryTransport {
    pub clients: Vec<Client>,
    /// Clients that fail this round (fault injection in tests and `simulate`).
    pub drop_out: BTreeSet<(usize, ClientId)>,
}

impl InMemoryTransport {
    pub fn new(clients: Vec<Client>) -> Self {
        InMemoryTransport { clients, drop_out: BTreeSet::new() }
    }
}

impl Transport for InMemoryTransport {
    fn exchange(&mut self, downloads: &[Download]) -> Vec<Result<Upload, PeerFailure>> {
        downloads
            .iter()
            .map(|d| {
                if self.drop_out.contains(&(d.round, d.client)) {
                    return Err(PeerFailure { client: d.client, reason: "dropped out".into() });
                }
                let client = self
                    .clients
                    .iter_mut()
                    .find(|c| c.id == d.client)
                    .ok_or_else(|| PeerFailure { client: d.client, reason: "no such client".into() })?;
                client.run_round(d).map_err(|e| PeerFailure { client: d.client, reason: e.to_string() })
            })
            .collect()
    }

    fn local_clients(&self) -> &[Client] {
        &self.clients
    }

    fn local_clients_mut(&mut self) -> &mut [Client] {
        &mut self.clients
    }
}

/// Round settings of the engine.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EngineConfig {
    pub rounds: usize,
    pub clients: usize,
    /// Fewest uploads a round needs to be aggregated.
    pub min_participants: usize,
    /// Rounds already finished (a resumed run restored their state); the engine runs
    /// rounds `completed_rounds + 1 ..= rounds`.
    #[serde(default)]
    pub completed_rounds: usize,
}

/// What one round did, for logs and reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RoundRecord {
    pub round: usize,
    pub participants: Vec<ClientId>,
    pub failures: Vec<PeerFailure>,
    pub rejected: Vec<PeerFailure>,
    /// Logical MiB (fp32) per client, down and up.
    pub mib_down_per_client: f64,
    pub mib_up_per_client: f64,
    pub client_metrics: Vec<(ClientId, ClientMetrics)>,
    pub server_steps: usize,
    pub server_mean_loss: f64,
    pub server_terms: Vec<(String, f64)>,
    pub notes: Vec<(String, String)>,
    pub seconds: f64,
}

/// An upload must carry exactly the tensors it was sent, with the same shapes, all
/// finite, for the round and client it was sent to.
pub fn validate_upload(download: &Download, upload: &Upload) -> Result<(), UploadRejection> {
    if upload.round != download.round {
        return Err(UploadRejection::RoundNotOpen { round: upload.round, open: download.round });
    }
    if upload.client != download.client {
        return Err(UploadRejection::Slot { client: download.client, claimed: upload.client });
    }
    let same = |sent: &TensorMap, got: &TensorMap, group: &'static str| -> Result<(), UploadRejection> {
        for (k, t) in sent {
            let key = || k.clone();
            let g = got.get(k).ok_or_else(|| UploadRejection::MissingTensor { group, key: key() })?;
            if g.shape != t.shape {
                return Err(UploadRejection::Shape {
                    group,
                    key: key(),
                    found: g.shape.clone(),
                    expected: t.shape.clone(),
                });
            }
            if g.data.iter().any(|v| !v.is_finite()) {
                return Err(UploadRejection::NonFinite { group, key: key() });
            }
        }
        if let Some(extra) = got.keys().find(|k| !sent.contains_key(*k)) {
            return Err(UploadRejection::Unsent { group, key: extra.clone() });
        }
        Ok(())
    };
    same(&download.adapter, &upload.adapter, "adapter")?;
    same(&download.head, &upload.head, "head")
}

/// A round's results sorted: the uploads accepted (validated against their downloads, the
/// first per client), the clients that failed, and the uploads refused with the reason.
pub struct Accepted {
    pub uploads: Vec<Upload>,
    pub failures: Vec<PeerFailure>,
    pub rejected: Vec<PeerFailure>,
}

/// Sort `results` of `round` against the `downloads` that were sent.
pub fn accept_uploads(
    round: usize,
    downloads: &[Download],
    results: Vec<Result<Upload, PeerFailure>>,
) -> Accepted {
    let mut uploads: Vec<Upload> = Vec::new();
    let (mut failures, mut rejected) = (Vec::new(), Vec::new());
    for result in results {
        match result {
            Err(f) => failures.push(f),
            Ok(u) => {
                let Some(d) = downloads.iter().find(|d| d.client == u.client) else {
                    let refusal = UploadRejection::NotIncluded { round, client: u.client };
                    rejected.push(PeerFailure { client: u.client, reason: refusal.to_string() });
                    continue;
                };
                // The first accepted upload stands; a replay or a second attempt is
                // refused without touching it.
                let verdict = if uploads.iter().any(|x| x.client == u.client) {
                    Err(UploadRejection::Replay { round })
                } else {
                    validate_upload(d, &u)
                };
                match verdict {
                    Ok(()) => uploads.push(u),
                    Err(refusal) => {
                        rejected.push(PeerFailure { client: u.client, reason: refusal.to_string() })
                    }
                }
            }
        }
    }
    Accepted { uploads, failures, rejected }
}

/// Run rounds `config.completed_rounds + 1 ..= config.rounds` (1-based) of `strategy`
/// over `transport`. After each round `on_round` sees its record and the strategy and
/// transport as the round left them (logs, state checkpoints); its error stops the run.
pub fn run_rounds<T: Transport>(
    strategy: &mut dyn Strategy,
    transport: &mut T,
    config: &EngineConfig,
    artifacts: &mut dyn ArtifactSink,
    mut on_round: impl FnMut(&RoundRecord, &dyn Strategy, &T) -> Result<(), FederationError>,
) -> Result<Vec<RoundRecord>, FederationError> {
    let all: Vec<ClientId> = (0..config.clients).collect();
    let mut records = Vec::new();
    for round in config.completed_rounds + 1..=config.rounds {
        let started = Instant::now();
        let downloads = strategy.configure_round(round, &all)?;
        let results = transport.exchange(&downloads);
        let Accepted { uploads, failures, rejected } = accept_uploads(round, &downloads, results);
        if uploads.len() < config.min_participants {
            let mut failures = failures;
            failures.extend(rejected);
            return Err(FederationError::TooFewParticipants {
                round,
                received: uploads.len(),
                needed: config.min_participants,
                failures,
            });
        }
        let report: AggregateReport = strategy.aggregate(round, &uploads, artifacts)?;
        let n = report.server_logs.len().max(1) as f64;
        let mut terms: Vec<(String, f64)> = Vec::new();
        if let Some(first) = report.server_logs.first() {
            for key in first.terms.keys() {
                let mean = report.server_logs.iter().filter_map(|l| l.terms.get(key)).sum::<f64>() / n;
                terms.push((key.clone(), mean));
            }
        }
        let record = RoundRecord {
            round,
            participants: uploads.iter().map(|u| u.client).collect(),
            failures,
            rejected,
            mib_down_per_client: downloads.first().map(|d| mib(d.params())).unwrap_or(0.0),
            mib_up_per_client: uploads.first().map(|u| mib(u.params())).unwrap_or(0.0),
            client_metrics: uploads.iter().map(|u| (u.client, u.metrics.clone())).collect(),
            server_steps: report.server_logs.len(),
            server_mean_loss: report.server_logs.iter().map(|l| l.loss).sum::<f64>() / n,
            server_terms: terms,
            notes: report.notes,
            seconds: started.elapsed().as_secs_f64(),
        };
        on_round(&record, &*strategy, &*transport)?;
        records.push(record);
    }
    Ok(records)
}
