//! MoSAIC's server under the routing studies outside the paper. Routers that also read
//! each sample's task evidence (`router_input = TokenAndTask`): the bank is built for the
//! base's evidence width, its evidence weights train, ride in the server MoE checkpoint
//! and survive a save and load, and the conversion to the global adapter ignores them.
//! Router exploration (`router_exploration_steps`): the routers learn from sampled
//! experts while the experts stay as installed.

use std::sync::Arc;

use burn::tensor::Device;
use robofl_adapters::{AdapterKind, Gating, LoraConfig, ModulePath, Part, RouterInput, TensorMap};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::TaskSuite;
use robofl_federation::client::{Client, ClientError};
use robofl_federation::engine::{run_rounds, EngineConfig, InMemoryTransport};
use robofl_federation::learner::{Learner, ServerSetup};
use robofl_federation::messages::Download;
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_federation::mosaic::{Mosaic, MosaicConfig};
use robofl_federation::strategy::{ArtifactSink, Deployment, FederationError, Strategy};
use robofl_model::optim::OptimConfig;
use robofl_model::{ModelConfig, WorldActionModel};

struct LastCheckpoint(Option<MoeCheckpoint>);

impl ArtifactSink for LastCheckpoint {
    fn save_moe(&mut self, c: &MoeCheckpoint) -> Result<(), FederationError> {
        self.0 = Some(c.clone());
        Ok(())
    }
}

/// One round of two clients (one task each) and `steps` server steps under `mosaic`:
/// the server MoE checkpoint and the deployment.
fn one_round(base: &WorldActionModel, mosaic: MosaicConfig, steps: usize) -> (MoeCheckpoint, Deployment) {
    let suite = TaskSuite::builtin();
    let lora = LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 };
    let clients: Vec<Client> = (0..2)
        .map(|k| {
            let demos: Arc<[_]> = collect_demonstrations(&suite, &[k * 4], 1, 13, 0.0).into();
            let learner = Learner::new(base, &AdapterKind::None, demos, OptimConfig::default(), 2, k as u64);
            Client::new(k, format!("client {k}"), learner.unwrap(), 2, 0.001, k as u64)
        })
        .collect();
    let server_demos = collect_demonstrations(&suite, &[3, 7], 1, 13, 0.0).into();
    let optim = OptimConfig { router_lr_scale: 10.0, ..OptimConfig::default() };
    let setup = ServerSetup { base, demos: server_demos, optim, steps, batch_size: 2, seed: 1 };
    let mut strategy = Mosaic::new("mosaic", mosaic, lora, 2, setup).unwrap();
    let mut transport = InMemoryTransport::new(clients);
    let mut sink = LastCheckpoint(None);
    let engine = EngineConfig { rounds: 1, clients: 2, min_participants: 2, completed_rounds: 0 };
    run_rounds(&mut strategy, &mut transport, &engine, &mut sink, |_, _, _| Ok(())).unwrap();
    (sink.0.expect("the server saved its MoE"), strategy.deployment())
}

fn tiny_base() -> (ModelConfig, WorldActionModel) {
    let config = ModelConfig::preset("tiny").unwrap();
    let base = WorldActionModel::new(&config, &AdapterKind::None, 5, &Device::flex().autodiff());
    (config, base)
}

#[test]
fn evidence_reading_routers_train_and_travel_in_the_server_checkpoint() {
    let (config, base) = tiny_base();
    let mosaic = MosaicConfig {
        fard: false,
        pcea: false,
        router_input: RouterInput::TokenAndTask,
        ..Default::default()
    };
    let (checkpoint, deployment) = one_round(&base, mosaic, 3);
    let width = config.task_evidence_width().unwrap();
    assert_eq!(checkpoint.adapter_kind.router_context(), width);
    let evidence_weights: Vec<_> = checkpoint
        .tensors
        .iter()
        .filter(|(k, _)| matches!(ModulePath::parse_key(k), Some((_, Part::RouterContext))))
        .collect();
    assert_eq!(evidence_weights.len(), config.adapted_modules().len());
    assert!(evidence_weights.iter().all(|(_, t)| t.shape == vec![2, width]));
    assert!(
        evidence_weights.iter().any(|(_, t)| t.data.iter().any(|v| *v != 0.0)),
        "the evidence weights start at zero and must have trained"
    );
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("server_moe.safetensors");
    checkpoint.save(&file).unwrap();
    let loaded = MoeCheckpoint::load(&file).unwrap();
    assert_eq!(loaded.adapter_kind, checkpoint.adapter_kind);
    assert_eq!(loaded.tensors, checkpoint.tensors);
    // The clients' deployment is a plain LoRA adapter: no router, no evidence weight.
    for deployed in deployment.clients.iter().chain([&deployment.server]) {
        assert!(matches!(deployed.kind, AdapterKind::Lora(_)), "{:?}", deployed.kind);
        assert!(deployed.adapter.keys().all(|k| !k.contains("router")));
    }
}

/// Router exploration trains the routers on sampled experts during the router-only
/// warm-up: the experts stay exactly as installed, the routers end elsewhere than after
/// the same warm-up with routed mixing, and the same seed explores the same way.
#[test]
fn router_exploration_moves_the_routers_alone_and_is_seeded() {
    let (_, base) = tiny_base();
    let warmup = MosaicConfig { fard: false, pcea: false, router_warmup_steps: 3, ..Default::default() };
    let exploring = MosaicConfig { router_exploration_steps: 2, ..warmup.clone() };
    let (routed, _) = one_round(&base, warmup, 3);
    let (explored, deployed) = one_round(&base, exploring.clone(), 3);
    let part = |c: &MoeCheckpoint, router: bool| -> Vec<(String, Vec<f32>)> {
        c.tensors
            .iter()
            .filter(|(k, _)| k.contains(".experts.") && k.contains("router") == router)
            .map(|(k, t)| (k.clone(), t.data.clone()))
            .collect()
    };
    assert!(!part(&routed, false).is_empty() && !part(&routed, true).is_empty());
    assert_eq!(part(&explored, false), part(&routed, false), "router-only steps hold the experts");
    assert_ne!(part(&explored, true), part(&routed, true), "exploration trains the routers differently");
    let (again, redeployed) = one_round(&base, exploring, 3);
    assert_eq!(part(&again, true), part(&explored, true), "same seed, same exploration");
    assert_eq!(redeployed.server.adapter, deployed.server.adapter);
}

/// A server's download is checked like a file: routers that would read evidence of a
/// width this model does not provide are refused before anything is built.
#[test]
fn a_download_asking_for_evidence_the_model_lacks_is_refused() {
    let config = ModelConfig::preset("tiny").unwrap();
    let base = WorldActionModel::new(&config, &AdapterKind::None, 5, &Device::flex().autodiff());
    let demos: Arc<[_]> = collect_demonstrations(&TaskSuite::builtin(), &[0], 1, 13, 0.0).into();
    let learner = Learner::new(&base, &AdapterKind::None, demos, OptimConfig::default(), 2, 0).unwrap();
    let mut client = Client::new(0, "client 0".into(), learner, 2, 0.001, 0);
    let width = config.task_evidence_width().unwrap();
    let download = Download {
        round: 1,
        client: 0,
        adapter_kind: AdapterKind::Experts {
            lora: LoraConfig::default(),
            experts: 2,
            top_k: 1,
            gating: Gating::TopK,
            router_context: width + 1,
        },
        adapter: TensorMap::new(),
        head: TensorMap::new(),
        expert_ids: None,
    };
    let err = client.run_round(&download).unwrap_err();
    assert!(matches!(err, ClientError::AdapterKind { client: 0, round: 1, .. }), "{err}");
    assert!(err.to_string().contains("router_context"), "{err}");
}
