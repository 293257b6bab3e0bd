//! Centralized LoRA: the pooled-data reference (paper, appendix "Comparison Fairness
//! with Centralized Training Baselines"). One LoRA and head, trained on the union of
//! every client's and the server's data, no silos and no rounds.

use std::sync::Arc;

use robofl_adapters::{AdapterKind, LoraConfig};
use robofl_data::Demonstration;
use robofl_model::optim::OptimConfig;
use robofl_model::trainer::{FlowMatchingOnly, StepLog};
use robofl_model::WorldActionModel;

use crate::learner::Learner;
use crate::strategy::{DeployedAdapter, Deployment, FederationError};

pub fn train_centralized(
    base: &WorldActionModel,
    lora: LoraConfig,
    pooled: Arc<[Demonstration]>,
    optim: OptimConfig,
    steps: usize,
    batch_size: usize,
    seed: u64,
) -> Result<(Deployment, Vec<StepLog>), FederationError> {
    let kind = AdapterKind::Lora(lora);
    let mut learner = Learner::new(base, &kind, pooled, optim, batch_size, seed)?;
    let logs = learner
        .train(steps, seed, &mut FlowMatchingOnly)
        .map_err(|source| FederationError::Training { who: "centralized LoRA".into(), source })?;
    let (adapter, head) = learner.exchanged();
    Ok((Deployment { clients: Vec::new(), server: DeployedAdapter { kind, adapter, head } }, logs))
}
