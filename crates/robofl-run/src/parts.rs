//! Everything a method's federation is built from — data, silos, base, strategy,
//! clients — built the same way for `robofl simulate` and for the networked
//! `robofl server` / `robofl client`, so both build bit-identical strategies and clients
//! from one config.

use std::path::Path;
use std::sync::Arc;

use robofl_adapters::init::derive_seed;
use robofl_adapters::{AdapterKind, RouterInput};
use robofl_data::io::save_policy_io;
use robofl_data::manifest::Manifest;
use robofl_data::suite::TaskId;
use robofl_data::Demonstration;
use robofl_federation::client::Client;
use robofl_federation::engine::EngineConfig;
use robofl_federation::fedavg::FedAvg;
use robofl_federation::fedmoe::FedMoe;
use robofl_federation::learner::{Learner, ServerSetup};
use robofl_federation::method::Method;
use robofl_federation::mosaic::Mosaic;
use robofl_federation::strategy::{Deployment, Strategy};
use robofl_model::{ModelConfig, WorldActionModel};

use crate::base::base_model;
use crate::corpus::{Corpus, Silos};
use crate::driver::Progress;
use crate::run_dir::save_deployment;
use crate::{RunConfig, RunError};

pub struct FederationParts {
    pub config: RunConfig,
    pub corpus: Corpus,
    pub silos: Silos,
    pub base: WorldActionModel,
    pub client_demos: Vec<Arc<[Demonstration]>>,
    pub server_demos: Arc<[Demonstration]>,
    /// E of FedMoE and FedVLA (the config's, or the client count).
    pub experts: usize,
    /// E_c of FedMoE (the config's, or E / 2).
    pub client_experts: usize,
}

impl FederationParts {
    /// Load the data and silos and load (or pretrain into `run_dir/base`) the base.
    /// `before_writing` runs once the data has loaded (a dataset's frames decoded) and
    /// before anything is written under `run_dir`: claiming the run directory there means
    /// a dataset that cannot be read leaves no run directory behind.
    pub fn open(
        config: &RunConfig,
        run_dir: &Path,
        before_writing: impl FnOnce() -> Result<(), RunError>,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Self, RunError> {
        let model_config = ModelConfig::load(&config.model)?;
        let corpus = Corpus::load(config, &model_config)?;
        let manifest = Manifest::load(&config.manifest)?;
        let silos = Silos::new(&manifest, &corpus.task_names())?;
        if silos.server.is_empty() && config.server_steps > 0 {
            return Err(RunError::Config {
                file: config.manifest.clone(),
                message: format!(
                    "the server group has no tasks, but server_steps = {}: the server refines on its own data \
                     (give it tasks or set server_steps = 0)",
                    config.server_steps
                ),
            });
        }
        let k = silos.clients.len();
        let (experts, client_experts) = expert_counts(config, k);
        check_against(config, &model_config, k)?;
        before_writing()?;
        let device = robofl_model::default_device();
        let base = base_model(config, &corpus, run_dir, &device.autodiff(), progress)?;
        let data_seed = derive_seed(config.seed, "demonstrations");
        let demos_of = |tasks: &[TaskId]| -> Arc<[Demonstration]> {
            corpus.training(tasks, config.episodes_per_task, data_seed, 0.0).into()
        };
        let client_demos: Vec<Arc<[Demonstration]>> =
            silos.clients.iter().map(|(_, t)| demos_of(t)).collect();
        let server_demos = server_demonstrations(config, &corpus, &silos, data_seed);
        Ok(FederationParts {
            config: config.clone(),
            corpus,
            silos,
            base,
            client_demos,
            server_demos,
            experts,
            client_experts,
        })
    }

    pub fn clients(&self) -> usize {
        self.silos.clients.len()
    }

    /// The server strategy of a federated `method`.
    pub fn strategy(&self, method: Method) -> Result<Box<dyn Strategy>, RunError> {
        let config = &self.config;
        let k = self.clients();
        let setup = ServerSetup {
            base: &self.base,
            demos: self.server_demos.clone(),
            optim: config.optim(config.rounds * config.server_steps),
            steps: config.server_steps,
            batch_size: config.server_batch_size,
            seed: derive_seed(config.seed, method.name()),
        };
        let lora = config.lora.clone();
        let top_k = config.routing.top_k;
        Ok(match method {
            Method::Centralized => {
                return Err(RunError::Config {
                    file: "--method".into(),
                    message: "centralized is not a federation: it has no server strategy".into(),
                })
            }
            Method::FedAvg => Box::new(FedAvg::new(lora, setup)?),
            Method::ForgeVla => Box::new(FedAvg::forgevla(lora, setup)?),
            Method::FedMoe => {
                Box::new(FedMoe::new(lora, k, self.experts, self.client_experts, top_k, setup)?)
            }
            Method::FedVla => Box::new(FedMoe::fedvla(lora, k, self.experts, top_k, setup)?),
            Method::Mosaic | Method::MosaicFard | Method::MosaicFardPcea => {
                Box::new(Mosaic::new(method.name(), config.mosaic_config(method), lora, k, setup)?)
            }
        })
    }

    /// Client `id` of a federated `method`: its silo's data and its seeds.
    pub fn client(&self, method: Method, id: usize) -> Result<Client, RunError> {
        let config = &self.config;
        let (name, _) = self.silos.clients.get(id).ok_or_else(|| RunError::Config {
            file: config.manifest.clone(),
            message: format!("there is no client {id} (the manifest has {})", self.clients()),
        })?;
        let client_seed = derive_seed(derive_seed(config.seed, method.name()), &format!("client{id}"));
        let learner = Learner::new(
            &self.base,
            &AdapterKind::None,
            self.client_demos[id].clone(),
            config.optim(config.rounds * config.local_steps),
            config.client_batch_size,
            client_seed,
        )?;
        Ok(Client::new(id, name.clone(), learner, config.local_steps, config.routing.lambda_aux, client_seed))
    }

    /// Every client of `method`, by slot.
    pub fn all_clients(&self, method: Method) -> Result<Vec<Client>, RunError> {
        (0..self.clients()).map(|id| self.client(method, id)).collect()
    }

    /// The engine settings of this federation.
    pub fn engine(&self, completed_rounds: usize) -> EngineConfig {
        let k = self.clients();
        EngineConfig {
            rounds: self.config.rounds,
            clients: k,
            min_participants: self.config.min_participants.min(k),
            completed_rounds,
        }
    }

    /// Write a deployment (and the data contract) under `method_dir/deployment/`.
    pub fn save_deployment(&self, method_dir: &Path, deployment: &Deployment) -> Result<(), RunError> {
        save_deployment(&method_dir.join("deployment"), deployment, &self.base.config)?;
        Ok(save_policy_io(&method_dir.join("deployment"), self.corpus.io())?)
    }
}

/// E and E_c of FedMoE and FedVLA: the config's, or the client count and half of it.
/// The server's demonstrations: its residual group's, plus (a study, see
/// [`RunConfig::server_client_task_episodes`]) episodes of every client task recorded
/// from the server's own seed.
fn server_demonstrations(
    config: &RunConfig,
    corpus: &Corpus,
    silos: &Silos,
    data_seed: u64,
) -> Arc<[Demonstration]> {
    let mut demos = corpus.training(&silos.server, config.episodes_per_task, data_seed, 0.0);
    if config.server_client_task_episodes > 0 {
        let client_tasks: Vec<TaskId> = silos.clients.iter().flat_map(|(_, t)| t.iter().copied()).collect();
        let own_seed = derive_seed(config.seed, "server client-task demonstrations");
        demos.extend(corpus.training(&client_tasks, config.server_client_task_episodes, own_seed, 0.0));
    }
    demos.into()
}

fn expert_counts(config: &RunConfig, clients: usize) -> (usize, usize) {
    let experts = if config.fedmoe.experts == 0 { clients } else { config.fedmoe.experts };
    let client_experts =
        if config.fedmoe.client_experts == 0 { (experts / 2).max(1) } else { config.fedmoe.client_experts };
    (experts, client_experts)
}

/// Check `config` against its model and manifest before anything is written or trained.
pub fn check_config(config: &RunConfig) -> Result<(), RunError> {
    let named = |key: &str, e: &dyn std::fmt::Display| RunError::Config {
        file: config.origin.clone(),
        message: format!("{key}: {e}"),
    };
    let model = ModelConfig::load(&config.model).map_err(|e| named("model", &e))?;
    let manifest = Manifest::load(&config.manifest).map_err(|e| named("manifest", &e))?;
    match &config.dataset {
        None => {
            let suite = robofl_data::TaskSuite::builtin();
            manifest.check_against(suite.tasks.iter().map(|t| t.name.as_str()))?;
        }
        // The dataset's metadata (not its frames) is cheap: a wrong path, a damaged
        // info.json or a task the dataset lacks is found before the run directory exists.
        Some(dataset) => {
            let opened = robofl_lerobot::LeRobotDataset::open(std::path::Path::new(&dataset.path))?;
            manifest.check_against(opened.tasks.iter().map(String::as_str))?;
        }
    }
    check_against(config, &model, manifest.num_clients())
}

/// What the config may only ask of this model and manifest: a rank no wider than the
/// narrowest adapted module, a quorum the clients can meet, a top-k within each routed
/// bank, executed actions within a chunk, routers that read only evidence the model gives.
fn check_against(config: &RunConfig, model: &ModelConfig, clients: usize) -> Result<(), RunError> {
    let (experts, client_experts) = expert_counts(config, clients);
    let bad = |message: String| Err(RunError::Config { file: config.origin.clone(), message });
    if let Err(e) = config.lora.check(model.narrowest_adapted_width()) {
        return bad(format!("lora.{e} of model '{}'", model.name));
    }
    if config.min_participants > clients {
        return bad(format!(
            "min_participants: {} is more than the {clients} clients of manifest '{}'",
            config.min_participants, config.manifest
        ));
    }
    if config.eval_execute > model.chunk_size {
        return bad(format!(
            "eval_execute: {} is more than the model's chunk of {} actions",
            config.eval_execute, model.chunk_size
        ));
    }
    if client_experts > experts {
        return bad(format!("fedmoe.client_experts: {client_experts} is more than the {experts} experts"));
    }
    if config.routing.router_input != RouterInput::Token && model.task_evidence_width().is_none() {
        return bad(format!(
            "routing.router_input: model '{}' provides no task evidence for its routers (use \"token\")",
            model.name
        ));
    }
    if config.methods.iter().any(|m| m.is_mosaic()) && clients > crate::limits::MAX_EXPERTS {
        return bad(format!(
            "manifest: {clients} clients of '{}' would be {clients} expert slots of MoSAIC's server MoE, more \
             than {}",
            config.manifest,
            crate::limits::MAX_EXPERTS
        ));
    }
    let top_k = config.routing.top_k;
    for &method in &config.methods {
        let bank = match method {
            m if m.is_mosaic() => clients,
            Method::FedMoe | Method::FedVla => experts,
            _ => continue,
        };
        if top_k > bank {
            return bad(format!(
                "routing.top_k: {top_k} is more than the {bank} experts {method} routes over"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn more_clients_than_expert_slots_are_refused_for_mosaic_only() {
        let model = ModelConfig::preset("tiny").expect("preset");
        let mut config = RunConfig::embedded_default();
        config.min_participants = 1;
        let too_many = crate::limits::MAX_EXPERTS + 1;
        let refused =
            check_against(&config, &model, too_many).expect_err("the default runs MoSAIC").to_string();
        assert!(refused.contains("manifest: 257 clients"), "{refused}");
        assert!(check_against(&config, &model, crate::limits::MAX_EXPERTS).is_ok());
        config.methods = vec![Method::FedAvg, Method::Centralized];
        assert!(check_against(&config, &model, too_many).is_ok(), "FedAvg has no expert slots");
    }
}
