//! FedAvg (McMahan et al., 2017) as federated LoRA: one adapter, its factors A and B
//! averaged separately, weighted by each client's training frames n_k. Like every
//! federated method here, the server then refines the averaged adapter and head on its
//! residual task group for the same server steps as MoSAIC (paper, appendix
//! "Configuration": all FL baselines follow the same training procedure); set
//! `server_steps = 0` for the textbook algorithm.

use robofl_adapters::init::derive_seed;
use robofl_adapters::{AdapterKind, LoraConfig, TensorMap};
use robofl_model::trainer::FlowMatchingOnly;

use crate::learner::{fresh_adapter, Learner, ServerSetup};
use crate::messages::{ClientId, Download, Upload};
use crate::state::StateBlob;
use crate::strategy::{
    downloads_for, restore_server_state, server_state, weighted_average, AggregateReport, ArtifactSink,
    DeployedAdapter, Deployment, FederationError, Strategy,
};

pub struct FedAvg {
    kind: AdapterKind,
    server: Learner,
    server_steps: usize,
    global: TensorMap,
    head: TensorMap,
    seed: u64,
}

impl FedAvg {
    pub fn new(lora: LoraConfig, setup: ServerSetup<'_>) -> Result<Self, FederationError> {
        let kind = AdapterKind::Lora(lora);
        let server = setup.learner(&kind)?;
        let (global, head) = fresh_adapter(setup.base, &kind, setup.seed);
        Ok(FedAvg { kind, server, server_steps: setup.steps, global, head, seed: setup.seed })
    }
}

impl Strategy for FedAvg {
    fn name(&self) -> &str {
        "fedavg"
    }

    fn configure_round(
        &mut self,
        round: usize,
        clients: &[ClientId],
    ) -> Result<Vec<Download>, FederationError> {
        Ok(downloads_for(round, clients, &self.kind, &self.head, |_| (self.global.clone(), None)))
    }

    fn aggregate(
        &mut self,
        round: usize,
        uploads: &[Upload],
        _: &mut dyn ArtifactSink,
    ) -> Result<AggregateReport, FederationError> {
        let mut report = AggregateReport::default();
        if !uploads.is_empty() {
            let adapters: Vec<(&TensorMap, f64)> =
                uploads.iter().map(|u| (&u.adapter, u.frames as f64)).collect();
            let heads: Vec<(&TensorMap, f64)> = uploads.iter().map(|u| (&u.head, u.frames as f64)).collect();
            self.global = weighted_average(&adapters);
            self.head = weighted_average(&heads);
        }
        if self.server_steps > 0 {
            self.server.load(&self.global, &self.head)?;
            let seed = derive_seed(self.seed, &format!("server/round{round}"));
            report.server_logs = self.server.train(self.server_steps, seed, &mut FlowMatchingOnly);
            (self.global, self.head) = self.server.exchanged();
        }
        Ok(report)
    }

    fn deployment(&self) -> Deployment {
        let global = DeployedAdapter {
            kind: self.kind.clone(),
            adapter: self.global.clone(),
            head: self.head.clone(),
        };
        Deployment { clients: Vec::new(), server: global }
    }

    fn save_state(&self) -> StateBlob {
        server_state(self.name(), &self.server, &[("global", &self.global), ("head", &self.head)])
    }

    fn restore_state(&mut self, state: &StateBlob) -> Result<(), FederationError> {
        [self.global, self.head] =
            restore_server_state(state, "fedavg", &mut self.server, ["global", "head"])?;
        Ok(())
    }
}
