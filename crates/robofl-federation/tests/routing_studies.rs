//! MoSAIC's server under the routing studies outside the paper. Routers that also read
//! each sample's task evidence (`router_input = TokenAndTask`): the bank is built for the
//! base's evidence width, its evidence weights train, ride in the server MoE checkpoint
//! and survive a save and load, and the conversion to the global adapter ignores them.
//! Router exploration (`router_exploration_steps`): the routers learn from sampled
//! experts while the experts stay as installed. Router assignment
//! (`router_assignment_steps`): each sample's best single expert, and router-only steps
//! towards it.

use std::sync::Arc;

use burn::tensor::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::ExpertMixing;
use robofl_adapters::{tensor_store, ForwardContext, InterventionScope, RouteIntervention};
use robofl_adapters::{AdapterKind, Gating, LoraConfig, ModulePath, Part, RouterInput, TensorMap};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::TaskSuite;
use robofl_federation::client::{Client, ClientError};
use robofl_federation::engine::{run_rounds, EngineConfig, InMemoryTransport};
use robofl_federation::learner::{Learner, ServerSetup};
use robofl_federation::messages::Download;
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_federation::mosaic::{Mosaic, MosaicConfig};
use robofl_federation::router_assignment::{best_single_experts, RouterAssignment};
use robofl_federation::strategy::{ArtifactSink, Deployment, FederationError, Strategy};
use robofl_model::batch::Batcher;
use robofl_model::data_parallel::{self, ShardedBatch};
use robofl_model::model::{is_action_head_path, is_adapter_path, FlowDraws};
use robofl_model::optim::OptimConfig;
use robofl_model::routing::PoolingMasks;
use robofl_model::trainer::FrameLoader;
use robofl_model::trainer::{FlowMatchingOnly, Objective};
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

/// The routers' and the experts' tensors of a server MoE checkpoint.
fn expert_bank_part(c: &MoeCheckpoint, router: bool) -> Vec<(String, Vec<f32>)> {
    c.tensors
        .iter()
        .filter(|(k, _)| k.contains(".experts.") && k.contains("router") == router)
        .map(|(k, t)| (k.clone(), t.data.clone()))
        .collect()
}

/// A study of the router-only warm-up (`study(warmup)` changes how its first steps train):
/// the experts stay exactly as installed, the routers end elsewhere than after the same
/// warm-up trained by the routed loss, and the same seed repeats the study.
fn check_router_warmup_study(what: &str, study: impl Fn(MosaicConfig) -> MosaicConfig) {
    let (_, base) = tiny_base();
    let warmup = MosaicConfig { fard: false, pcea: false, router_warmup_steps: 3, ..Default::default() };
    let studied = study(warmup.clone());
    let (routed, _) = one_round(&base, warmup, 3);
    let (trained, deployed) = one_round(&base, studied.clone(), 3);
    assert!(!expert_bank_part(&routed, false).is_empty() && !expert_bank_part(&routed, true).is_empty());
    assert_eq!(expert_bank_part(&trained, false), expert_bank_part(&routed, false), "{what}: experts held");
    assert_ne!(
        expert_bank_part(&trained, true),
        expert_bank_part(&routed, true),
        "{what}: routers move otherwise"
    );
    let (again, redeployed) = one_round(&base, studied, 3);
    assert_eq!(
        expert_bank_part(&again, true),
        expert_bank_part(&trained, true),
        "{what}: same seed, same routers"
    );
    assert_eq!(redeployed.server.adapter, deployed.server.adapter);
}

/// Router exploration trains the routers on sampled experts during the router-only warm-up.
#[test]
fn router_exploration_moves_the_routers_alone_and_is_seeded() {
    check_router_warmup_study("exploration", |w| MosaicConfig { router_exploration_steps: 2, ..w });
}

/// Router assignment trains them towards each sample's best single expert.
#[test]
fn router_assignment_moves_the_routers_alone_and_is_seeded() {
    check_router_warmup_study("assignment", |w| MosaicConfig { router_assignment_steps: 2, ..w });
}

/// A two-expert server model whose experts differ, five frames of two tasks in a batch of
/// two shards, and the step's flow draws.
struct AssignmentFixture {
    config: ModelConfig,
    model: WorldActionModel,
    batcher: Batcher,
    frames: Vec<robofl_data::TrainingFrame>,
    batch: ShardedBatch,
    draws: FlowDraws,
    device: Device,
}

fn assignment_fixture() -> AssignmentFixture {
    let (config, base) = tiny_base();
    let (mut checkpoint, _) =
        one_round(&base, MosaicConfig { fard: false, pcea: false, ..Default::default() }, 2);
    // Two local steps leave the experts' B near zero: give each expert its own B, so that
    // the forced forwards differ.
    for (key, tensor) in checkpoint.tensors.iter_mut().filter(|(k, _)| k.ends_with(".experts.lora_b")) {
        let salt = key.len() as f32;
        for (i, v) in tensor.data.iter_mut().enumerate() {
            *v = 0.3 * (i as f32 * 0.7 + salt).sin();
        }
    }
    let model = base.clone().with_adapters(&checkpoint.adapter_kind, 0);
    let model =
        tensor_store::apply(model, &checkpoint.tensors, |p| is_adapter_path(p) || is_action_head_path(p))
            .unwrap();
    let demos: Arc<[_]> = collect_demonstrations(&TaskSuite::builtin(), &[0, 5], 2, 17, 0.0).into();
    let batcher = Batcher::new(&config, robofl_data::frames::action_width(&demos));
    let mut loader = FrameLoader::new(demos.clone(), config.frame_spec_for(&demos).unwrap(), 3);
    let frames = loader.next_batch(5);
    let refs: Vec<_> = frames.iter().collect();
    let device = Device::flex().autodiff();
    let batch = ShardedBatch::new(&batcher, &refs, 2, &device);
    let [_, h, a] = batch.shards[0].actions.dims();
    let draws = FlowDraws::draw(5, h * a, &mut ChaCha8Rng::seed_from_u64(9));
    AssignmentFixture { config, model, batcher, frames, batch, draws, device }
}

/// A sample's best single expert, found in a sharded batch, is the slot whose forward with
/// every bank forced to it gives that sample, alone in a batch of one, the lowest action
/// loss; its margin is `1 − L_best / L_next` of those losses.
#[test]
fn best_single_experts_are_each_samples_lowest_forced_loss() {
    let AssignmentFixture { model, batcher, frames, batch, draws, device, .. } = assignment_fixture();
    let assigned = best_single_experts(&model, &batch, &draws, 2).concat();
    let targets: Vec<usize> = assigned.iter().map(|(e, _)| *e).collect();
    assert_eq!(targets.len(), 5);
    let mut differing = 0;
    for (i, frame) in frames.iter().enumerate() {
        let alone = batcher.training(&[frame], &device);
        let losses: Vec<f32> = (0..2)
            .map(|e| {
                let mut ctx = ForwardContext::eval();
                ctx.intervention = Some((InterventionScope::Every, RouteIntervention::Expert(e)));
                model.loss_on(&alone, &draws.rows(i..i + 1), None, &mut ctx).action.into_scalar::<f32>()
            })
            .collect();
        let gap = losses[1] - losses[0];
        // Batched and one-sample forwards round differently: a near tie may go either way.
        if gap.abs() > 1e-4 * losses[0].abs().max(1e-3) {
            differing += 1;
            assert_eq!(targets[i], usize::from(gap < 0.0), "sample {i}: forced losses {losses:?}");
            let (best, next) = (losses[0].min(losses[1]), losses[0].max(losses[1]));
            let margin = assigned[i].1;
            assert!(
                (margin - (1.0 - best / next)).abs() < 1e-3,
                "sample {i}: margin {margin}, losses {losses:?}"
            );
        }
    }
    assert!(differing > 0, "the two experts should fit some sample differently");
}

/// The assignment term of a step, computed on the host from the routers' recorded dense
/// probabilities: per bank, the margin-weighted mean over the pooled tokens of
/// `−ln p_{e*(b)}`, then the mean over the banks; it is added, times λ_assign, to the
/// objective it joins.
#[test]
fn assignment_term_is_the_margin_weighted_cross_entropy_of_the_routers() {
    let AssignmentFixture { config, model, batch, draws, .. } = assignment_fixture();
    let flow_only =
        data_parallel::forward(&model, &batch, &draws, 4, ExpertMixing::Routed, &mut FlowMatchingOnly);
    let mut inner = FlowMatchingOnly;
    let weight = 2.5;
    let mut objective = RouterAssignment::new(2, config.chunk_size, weight, &mut inner);
    objective.prepare(&model, &batch, &draws);
    let step = data_parallel::forward(&model, &batch, &draws, 4, ExpertMixing::Routed, &mut objective);
    let term = step.terms["assignment"];
    let added = step.losses.total - flow_only.losses.total;
    assert!(
        (added - weight as f64 * term).abs() < 1e-5,
        "λ_assign times the term joins the flow-matching loss: {added} vs {weight} × {term}"
    );
    assert_eq!(step.losses.action, flow_only.losses.action);
    let assigned = best_single_experts(&model, &batch, &draws, 2);
    // Per bank: (Σ m_b · −ln p, Σ m_b) over both shards' pooled tokens.
    let mut per_bank: Vec<(f64, f64)> = Vec::new();
    for (k, shard) in batch.shards.iter().enumerate() {
        let mut ctx = ForwardContext::train_shard(4, k as u64);
        model.loss_on(shard, &draws.rows(batch.ranges[k].clone()), None, &mut ctx);
        let masks = PoolingMasks::new(&shard.obs, config.chunk_size);
        per_bank.resize(ctx.routes.len(), (0.0, 0.0));
        for (bank, record) in ctx.routes.iter().enumerate() {
            let [b, n, e] = record.probs.dims();
            let probs: Vec<f32> =
                record.probs.clone().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            let pooled = masks.pooled_tokens(record.module);
            for sample in 0..b {
                let (target, margin) = assigned[k][sample];
                for token in (0..n).filter(|t| pooled[sample * n + t]) {
                    let p = probs[(sample * n + token) * e + target] as f64;
                    per_bank[bank].0 += margin as f64 * -p.ln();
                    per_bank[bank].1 += margin as f64;
                }
            }
        }
    }
    let want = per_bank.iter().map(|(nll, w)| nll / w).sum::<f64>() / per_bank.len() as f64;
    assert!(want > 0.0 && (term - want).abs() < 1e-4 * want, "term {term}, host {want}");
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
