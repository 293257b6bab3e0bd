//! A federated client (paper, Method §MoSAIC; appendix "Parameter exchange", "Sampling
//! and update accounting"): one adapter on every adapted module plus the shared action
//! head, L local steps per round over a shuffled frame-level loader, optimizer state kept
//! across rounds; it uploads adapter factors and head weights only.

use std::time::Instant;

use robofl_adapters::{init::derive_seed, AdapterKind, TensorStoreError};
use robofl_model::trainer::FlowMatchingOnly;

use crate::learner::Learner;
use crate::messages::{ClientId, ClientMetrics, Download, Upload};
use crate::objective::RoutedObjective;
use crate::state::{StateBlob, StateError};

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("client {client}: received a download addressed to client {addressed}")]
    Misaddressed { client: ClientId, addressed: ClientId },
    #[error("client {client}: round {round} download: {source}")]
    Download { client: ClientId, round: usize, source: TensorStoreError },
    #[error("client {client}: round {round} download: adapter kind: {source}")]
    AdapterKind { client: ClientId, round: usize, source: robofl_adapters::AdapterKindError },
    #[error("client {client}: round {round} local training: {source}")]
    Training { client: ClientId, round: usize, source: robofl_model::trainer::NonFinite },
}

pub struct Client {
    pub id: ClientId,
    pub name: String,
    learner: Learner,
    pub local_steps: usize,
    /// λ_aux for client-side routed experts (FedMoE).
    pub lambda_aux: f32,
    seed: u64,
}

impl Client {
    pub fn new(
        id: ClientId,
        name: String,
        learner: Learner,
        local_steps: usize,
        lambda_aux: f32,
        seed: u64,
    ) -> Self {
        Client { id, name, learner, local_steps, lambda_aux, seed }
    }

    pub fn frames(&self) -> usize {
        self.learner.frames
    }

    /// The client's learner (adapter, head, optimizer, loader position).
    pub fn save_state(&self) -> StateBlob {
        let mut s = StateBlob::new();
        s.put_json("client", &self.id);
        self.learner.save_state(&mut s, "learner");
        s
    }

    pub fn restore_state(&mut self, state: &StateBlob) -> Result<(), StateError> {
        let id: ClientId = state.json("client")?;
        if id != self.id {
            return Err(state.error("client", format!("saved by client {id}, not client {}", self.id)));
        }
        self.learner.restore_state(state, "learner")
    }

    /// Install the download, train `local_steps`, upload.
    pub fn run_round(&mut self, download: &Download) -> Result<Upload, ClientError> {
        if download.client != self.id {
            return Err(ClientError::Misaddressed { client: self.id, addressed: download.client });
        }
        let started = Instant::now();
        // The server's word for what to train is checked like any other input.
        self.learner
            .config()
            .check_adapter_kind(&download.adapter_kind)
            .map_err(|source| ClientError::AdapterKind { client: self.id, round: download.round, source })?;
        let round_seed = derive_seed(self.seed, &format!("client{}/round{}", self.id, download.round));
        self.learner.set_kind(&download.adapter_kind, round_seed);
        self.learner.load(&download.adapter, &download.head).map_err(|source| ClientError::Download {
            client: self.id,
            round: download.round,
            source,
        })?;
        let (logs, usage) = match &download.adapter_kind {
            AdapterKind::Experts { experts, top_k, .. } => {
                let mut objective = RoutedObjective {
                    lambda_aux: self.lambda_aux,
                    lambda_fard: 0.0,
                    top_k: *top_k,
                    chunk: self.learner.config().chunk_size,
                    evidence: None,
                    usage: Some((vec![0.0; *experts], 0)),
                    routing: None,
                };
                let logs = self.learner.train(self.local_steps, round_seed, &mut objective);
                let usage = objective.usage.map(|(s, n)| s.iter().map(|v| v / n.max(1) as f64).collect());
                (logs, usage)
            }
            _ => (self.learner.train(self.local_steps, round_seed, &mut FlowMatchingOnly), None),
        };
        let logs =
            logs.map_err(|source| ClientError::Training { client: self.id, round: download.round, source })?;
        let (adapter, head) = self.learner.exchanged();
        let n = logs.len().max(1) as f64;
        Ok(Upload {
            round: download.round,
            client: self.id,
            adapter,
            head,
            frames: self.learner.frames,
            expert_usage: usage,
            metrics: ClientMetrics {
                steps: logs.len(),
                mean_loss: logs.iter().map(|l| l.loss).sum::<f64>() / n,
                mean_action_loss: logs.iter().map(|l| l.action_loss).sum::<f64>() / n,
                seconds: started.elapsed().as_secs_f64(),
            },
        })
    }
}
