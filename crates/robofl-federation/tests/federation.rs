//! Federation behaviour: slotting, conversion, redistribution, the round engine, a short
//! federation end to end, and the communication accounting of the paper's Table 3.

use std::sync::Arc;

use burn::tensor::Device;
use robofl_adapters::lowrank::LoraFactors;
use robofl_adapters::pcea::Evidence;
use robofl_adapters::ModulePath;
use robofl_adapters::{AdapterKind, Gating, HostTensor, LoraConfig, TensorMap};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::TaskSuite;
use robofl_data::Demonstration;
use robofl_federation::client::Client;
use robofl_federation::comm::resources;
use robofl_federation::conversion::{global_adapter, personalized_adapter, ConversionWeights};
use robofl_federation::engine::{run_rounds, validate_upload, EngineConfig, InMemoryTransport};
use robofl_federation::fedavg::FedAvg;
use robofl_federation::fedmoe::FedMoe;
use robofl_federation::learner::{Learner, ServerSetup};
use robofl_federation::messages::Download;
use robofl_federation::method::Method;
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_federation::mosaic::{Mosaic, MosaicConfig};
use robofl_federation::slot::{install_slot, slot_factors, SlotError};
use robofl_federation::strategy::{ArtifactSink, FederationError, NoArtifacts, Strategy};
use robofl_model::optim::OptimConfig;
use robofl_model::{ModelConfig, WorldActionModel};

/// A module path written out in a test.
fn m(path: &str) -> ModulePath {
    path.parse().expect("a valid module path")
}

fn bank(experts: usize, r: usize, d_in: usize, d_out: usize, offset: f32) -> TensorMap {
    let mut m = TensorMap::new();
    let a: Vec<f32> = (0..experts * r * d_in).map(|i| offset + (i as f32 * 0.37).sin()).collect();
    let b: Vec<f32> = (0..experts * d_out * r).map(|i| offset + (i as f32 * 0.91).cos()).collect();
    m.insert("layers.0.und.mlp.up_proj.experts.lora_a".into(), HostTensor::new(vec![experts, r, d_in], a));
    m.insert("layers.0.und.mlp.up_proj.experts.lora_b".into(), HostTensor::new(vec![experts, d_out, r], b));
    m.insert(
        "layers.0.und.mlp.up_proj.experts.router.weight".into(),
        HostTensor::new(vec![experts, d_in], vec![0.5; experts * d_in]),
    );
    m
}

fn lora_upload(r: usize, d_in: usize, d_out: usize, seed: f32) -> TensorMap {
    let mut m = TensorMap::new();
    m.insert(
        "layers.0.und.mlp.up_proj.lora.lora_a".into(),
        HostTensor::new(vec![r, d_in], (0..r * d_in).map(|i| seed * i as f32).collect()),
    );
    m.insert(
        "layers.0.und.mlp.up_proj.lora.lora_b".into(),
        HostTensor::new(vec![d_out, r], (0..d_out * r).map(|i| seed - i as f32).collect()),
    );
    m
}

/// Paper, "Adapter Slotting": upload k overwrites slot k bit for bit; nothing is averaged.
#[test]
fn slot_install_does_not_average() {
    let mut experts = bank(3, 2, 5, 4, 0.0);
    let before = experts.clone();
    let upload = lora_upload(2, 5, 4, 0.125);
    install_slot(&mut experts, 1, &upload).unwrap();
    let got = slot_factors(&experts, m("layers.0.und.mlp.up_proj"), 1).unwrap();
    assert_eq!(got.a.data, upload["layers.0.und.mlp.up_proj.lora.lora_a"].data);
    assert_eq!(got.b.data, upload["layers.0.und.mlp.up_proj.lora.lora_b"].data);
    for e in [0, 2] {
        let old = slot_factors(&before, m("layers.0.und.mlp.up_proj"), e).unwrap();
        let now = slot_factors(&experts, m("layers.0.und.mlp.up_proj"), e).unwrap();
        assert_eq!((old.a.data, old.b.data), (now.a.data, now.b.data), "slot {e} untouched");
    }
    let router = "layers.0.und.mlp.up_proj.experts.router.weight";
    assert_eq!(experts[router], before[router], "routers stay on the server, untouched");
}

#[test]
fn a_bad_upload_leaves_every_slot_as_it_was() {
    let mut experts = bank(3, 2, 5, 4, 0.0);
    let before = experts.clone();
    let wrong = lora_upload(2, 6, 4, 1.0);
    assert!(matches!(install_slot(&mut experts, 0, &wrong), Err(SlotError::Shape { client: 0, .. })));
    assert!(matches!(
        install_slot(&mut experts, 5, &lora_upload(2, 5, 4, 1.0)),
        Err(SlotError::NoSlot { client: 5, .. })
    ));
    assert!(matches!(install_slot(&mut experts, 0, &TensorMap::new()), Err(SlotError::MissingModule { .. })));
    assert_eq!(experts, before);
}

fn dense(f: &LoraFactors, gamma: f64) -> Vec<f64> {
    let (r, d_in, d_out) = (f.rank(), f.d_in(), f.d_out());
    let mut out = vec![0.0; d_out * d_in];
    for i in 0..d_out {
        for j in 0..d_in {
            for k in 0..r {
                out[i * d_in + j] += gamma * f.b.data[i * r + k] as f64 * f.a.data[k * d_in + j] as f64;
            }
        }
    }
    out
}

fn assert_dense_close(got: &[f64], want: &[f64]) {
    let scale = want.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1.0);
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() <= 1e-4 * scale, "got {g}, want {w}");
    }
}

fn adapter_factors(m: &TensorMap, module: &str) -> LoraFactors {
    LoraFactors {
        a: m[&format!("{module}.lora.lora_a")].clone(),
        b: m[&format!("{module}.lora.lora_b")].clone(),
    }
}

/// Paper, "Global Adapter Conversion" (uniform weights, vanilla MoSAIC) and
/// "Personalized Adapter Redistribution": `Π_r(½ ΔW_k + ½ ΔW_glob)`. Ranks are chosen so
/// that `Π_r` is exact, which makes the dense sums the reference.
#[test]
fn conversion_and_redistribution_match_dense_sums() {
    let (e, r, d_in, d_out, gamma) = (2, 2, 7, 5, 2.0);
    let experts = bank(e, r, d_in, d_out, 0.1);
    let module = "layers.0.und.mlp.up_proj";
    let global = global_adapter(&experts, gamma, 4, &ConversionWeights::Uniform).unwrap();
    let slots: Vec<Vec<f64>> =
        (0..e).map(|k| dense(&slot_factors(&experts, m(module), k).unwrap(), gamma)).collect();
    let mean: Vec<f64> = (0..d_out * d_in).map(|i| (slots[0][i] + slots[1][i]) / 2.0).collect();
    let g = dense(&adapter_factors(&global, module), gamma);
    assert_dense_close(&g, &mean);
    let personal = personalized_adapter(&experts, &global, 1, gamma, 4).unwrap();
    let p = dense(&adapter_factors(&personal, module), gamma);
    let want: Vec<f64> = (0..d_out * d_in).map(|i| 0.5 * slots[1][i] + 0.5 * mean[i]).collect();
    assert_dense_close(&p, &want);
    assert_eq!(
        personal[&format!("{module}.lora.lora_a")].shape,
        vec![4, d_in],
        "standard LoRA factors of rank r"
    );
}

/// Paper, §PCEA: matched modules use their triplet's w̃, the state projection is
/// uniform.
#[test]
fn pcea_conversion_uses_triplet_weights_and_uniform_state_projection() {
    let mut ev = Evidence::new(2);
    ev.add("layers.0.mlp.up_proj", &[0.9, 0.1], &[0.8, 0.2], &[0.7, 0.3]);
    let w = robofl_adapters::pcea::pcea_weights(&ev).unwrap();
    let conv = ConversionWeights::Pcea(w.clone());
    assert_eq!(conv.for_module(m("layers.0.act.mlp.up_proj"), 2), w.triplets["layers.0.mlp.up_proj"]);
    assert_eq!(conv.for_module(m("layers.0.und.mlp.up_proj"), 2), w.triplets["layers.0.mlp.up_proj"]);
    assert_eq!(conv.for_module(m("layers.1.gen.self_attn.q_proj"), 2), w.global, "unobserved triplet uses w̄");
    assert_eq!(conv.for_module(m("state_proj"), 2), vec![0.5, 0.5]);
    // The weighted conversion is Π_r of Σ w̃_e ΔW_e.
    let experts = bank(2, 2, 6, 4, 0.3);
    let global = global_adapter(&experts, 2.0, 4, &conv).unwrap();
    let module = "layers.0.und.mlp.up_proj";
    let wt = &w.triplets["layers.0.mlp.up_proj"];
    let s: Vec<Vec<f64>> =
        (0..2).map(|k| dense(&slot_factors(&experts, m(module), k).unwrap(), 2.0)).collect();
    let want: Vec<f64> = (0..24).map(|i| wt[0] * s[0][i] + wt[1] * s[1][i]).collect();
    assert_dense_close(&dense(&adapter_factors(&global, module), 2.0), &want);
}

type Demos = Arc<[Demonstration]>;

fn tiny_world() -> (WorldActionModel, Vec<Demos>, Demos) {
    let config = ModelConfig::preset("tiny").unwrap();
    let base = WorldActionModel::new(&config, &AdapterKind::None, 7, &Device::flex().autodiff());
    let suite = TaskSuite::builtin();
    let clients = (0..4).map(|k| collect_demonstrations(&suite, &[k * 4], 1, 11, 0.0).into()).collect();
    let server = collect_demonstrations(&suite, &[3, 7], 1, 11, 0.0).into();
    (base, clients, server)
}

fn lora() -> LoraConfig {
    LoraConfig { rank: 4, alpha: 8.0, dropout: 0.05 }
}

fn clients(base: &WorldActionModel, demos: &[Arc<[Demonstration]>]) -> Vec<Client> {
    demos
        .iter()
        .enumerate()
        .map(|(k, d)| {
            let learner =
                Learner::new(base, &AdapterKind::None, d.clone(), OptimConfig::default(), 2, k as u64)
                    .unwrap();
            Client::new(k, format!("client {k}"), learner, 2, 0.001, k as u64)
        })
        .collect()
}

/// Server refinement of `steps` steps at batch 2 on the server's demonstrations.
fn setup<'a>(base: &'a WorldActionModel, server: &Demos, steps: usize, seed: u64) -> ServerSetup<'a> {
    ServerSetup { base, demos: server.clone(), optim: OptimConfig::default(), steps, batch_size: 2, seed }
}

fn mosaic(base: &WorldActionModel, server: &Arc<[Demonstration]>, pcea: bool) -> Mosaic {
    let config = MosaicConfig { fard: true, pcea, ..MosaicConfig::default() };
    Mosaic::new("robofl", config, lora(), 4, setup(base, server, 2, 3)).unwrap()
}

struct Keep(Vec<MoeCheckpoint>);

impl ArtifactSink for Keep {
    fn save_moe(&mut self, c: &MoeCheckpoint) -> Result<(), FederationError> {
        self.0.push(c.clone());
        Ok(())
    }
}

/// Two rounds of MoSAIC + FARD + PCEA with four clients: uploads carry adapter factors
/// and head only; the checkpoint saved before conversion reproduces the deployed global
/// adapter offline; the same seed gives the same result.
#[test]
fn mosaic_federation_runs_and_is_deterministic() {
    let (base, client_demos, server_demos) = tiny_world();
    let run = || {
        let mut strategy = mosaic(&base, &server_demos, true);
        let mut transport = InMemoryTransport::new(clients(&base, &client_demos));
        let mut keep = Keep(Vec::new());
        let engine = EngineConfig { rounds: 2, clients: 4, min_participants: 4, completed_rounds: 0 };
        let records =
            run_rounds(&mut strategy, &mut transport, &engine, &mut keep, |_, _, _| Ok(())).unwrap();
        (strategy.deployment(), records, keep.0)
    };
    let (deployment, records, checkpoints) = run();
    assert_eq!(records.len(), 2);
    assert!(records.iter().all(|r| r.participants == vec![0, 1, 2, 3] && r.server_steps == 2));
    assert!(records[1].server_terms.iter().any(|(k, _)| k == "fard"));
    // Routing evidence per layer and path: normalized entropies in [0, 1], usage rows of
    // E = 4 that sum to 1.
    let note = |key: &str| -> serde_json::Value {
        let (_, v) = records[1].notes.iter().find(|(k, _)| k == key).expect(key);
        serde_json::from_str(v).unwrap()
    };
    let entropy = note("routing_entropy");
    let groups = entropy.as_object().unwrap();
    assert!(groups.contains_key("layers.0.act") && groups.contains_key("layers.1.und"), "{entropy}");
    assert!(groups.values().all(|h| (0.0..=1.0).contains(&h.as_f64().unwrap())), "{entropy}");
    for (group, usage) in note("expert_usage").as_object().unwrap() {
        let row: Vec<f64> = usage.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(row.len(), 4, "{group}");
        assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{group}: {row:?}");
    }
    assert_eq!(checkpoints.len(), 2);
    let last = &checkpoints[1];
    let ev = last.evidence.as_ref().expect("PCEA collected evidence");
    assert!(ev.triplets.values().all(|t| t.samples > 0));
    // Offline conversion of the saved checkpoint gives the deployed global adapter.
    let experts: TensorMap = last
        .tensors
        .iter()
        .filter(|(k, _)| k.contains(".experts."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let weights = ConversionWeights::Pcea(robofl_adapters::pcea::pcea_weights(ev).unwrap());
    let offline = global_adapter(&experts, lora().scale() as f64, 4, &weights).unwrap();
    assert_eq!(offline, deployment.server.adapter);
    // Routers live on the server and persist: round 2 continues from round 1's routers
    // instead of a fresh initialisation.
    let kind =
        AdapterKind::Experts { lora: lora(), experts: 4, top_k: 2, gating: Gating::TopK, router_context: 0 };
    let (fresh, _) = robofl_federation::learner::fresh_adapter(
        &base,
        &kind,
        robofl_adapters::init::derive_seed(3, "server"),
    );
    let router = "layers.0.act.self_attn.q_proj.experts.router.weight";
    assert_ne!(checkpoints[0].tensors[router], fresh[router], "round 1 trained the router");
    assert_ne!(checkpoints[1].tensors[router], checkpoints[0].tensors[router], "round 2 trained it further");
    let step = |x: &HostTensor, y: &HostTensor| {
        x.data.iter().zip(&y.data).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
    };
    let from_round1 = step(&checkpoints[1].tensors[router], &checkpoints[0].tensors[router]);
    let from_fresh = step(&checkpoints[1].tensors[router], &fresh[router]);
    assert!(
        from_fresh > from_round1,
        "round 2 started from round 1's router ({from_round1} vs {from_fresh})"
    );
    let (again, _, _) = run();
    assert_eq!(again.server.adapter, deployment.server.adapter, "same seed, same global adapter");
    assert_eq!(again.clients[2].adapter, deployment.clients[2].adapter);
}

/// Uploads carry only adapter factors and the action head; a dropped client keeps its
/// previous expert in its slot.
#[test]
fn dropped_client_keeps_its_slot_and_uploads_hold_no_base_weights() {
    let (base, client_demos, server_demos) = tiny_world();
    let mut strategy = mosaic(&base, &server_demos, false);
    let mut transport = InMemoryTransport::new(clients(&base, &client_demos));
    let downloads = strategy.configure_round(1, &[0, 1, 2, 3]).unwrap();
    let uploads: Vec<_> = transport.exchange_all(&downloads);
    for u in &uploads {
        assert!(u.adapter.keys().all(|k| k.contains(".lora.")), "only LoRA factors");
        assert!(u.head.keys().all(|k| k.starts_with("action_")), "only the action head");
    }
    let mut keep = Keep(Vec::new());
    strategy.aggregate(1, &uploads, &mut keep).unwrap();
    let slot3_after_round1 = slot_factors(&keep.0[0].tensors, m("layers.1.act.mlp.down_proj"), 3).unwrap();
    // Round 2 without client 3: its slot is not overwritten by anyone.
    let downloads = strategy.configure_round(2, &[0, 1, 2]).unwrap();
    let uploads = transport.exchange_all(&downloads);
    let before_server = slot3_after_round1.a.data.clone();
    strategy.aggregate(2, &uploads, &mut keep).unwrap();
    let slot3 = slot_factors(&keep.0[1].tensors, m("layers.1.act.mlp.down_proj"), 3).unwrap();
    // The server refined it for two steps, but it was not replaced by another upload.
    let moved: f32 = slot3.a.data.iter().zip(&before_server).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(moved < 0.05, "slot 3 stays client 3's expert (max change {moved})");
}

trait ExchangeAll {
    fn exchange_all(&mut self, d: &[Download]) -> Vec<robofl_federation::messages::Upload>;
}

impl ExchangeAll for InMemoryTransport {
    fn exchange_all(&mut self, d: &[Download]) -> Vec<robofl_federation::messages::Upload> {
        use robofl_federation::engine::Transport;
        self.exchange(d).into_iter().map(|r| r.unwrap()).collect()
    }
}

/// The engine refuses non-finite, mis-shaped and wrong-round uploads before they reach
/// a strategy.
#[test]
fn engine_validates_uploads_against_their_download() {
    let (base, client_demos, server_demos) = tiny_world();
    let mut strategy = FedAvg::new(lora(), setup(&base, &server_demos, 1, 0)).unwrap();
    let mut transport = InMemoryTransport::new(clients(&base, &client_demos[..1]));
    let downloads = strategy.configure_round(1, &[0]).unwrap();
    let upload = transport.exchange_all(&downloads).remove(0);
    assert!(validate_upload(&downloads[0], &upload).is_ok());
    let key = upload.adapter.keys().next().unwrap().clone();
    let mut nan = upload.clone();
    nan.adapter.get_mut(&key).unwrap().data[0] = f32::NAN;
    assert!(validate_upload(&downloads[0], &nan).unwrap_err().to_string().contains("non-finite"));
    let mut shape = upload.clone();
    shape.adapter.insert(key.clone(), HostTensor::new(vec![1], vec![0.0]));
    assert!(validate_upload(&downloads[0], &shape).unwrap_err().to_string().contains("shape"));
    let mut late = upload.clone();
    late.round = 7;
    assert!(validate_upload(&downloads[0], &late).unwrap_err().to_string().contains("round 7"));
    let mut extra = upload;
    extra.adapter.insert("und_token_embed".into(), HostTensor::new(vec![1], vec![0.0]));
    assert!(validate_upload(&downloads[0], &extra).unwrap_err().to_string().contains("was not sent"));
}

/// FedMoE: each client trains a sub-MoE of its assigned experts; each expert becomes the
/// mean of its holders.
#[test]
fn fedmoe_clients_train_sub_moes() {
    let (base, client_demos, server_demos) = tiny_world();
    let mut strategy = FedMoe::new(lora(), 4, 4, 2, 2, setup(&base, &server_demos, 0, 0)).unwrap();
    let mut transport = InMemoryTransport::new(clients(&base, &client_demos));
    let engine = EngineConfig { rounds: 1, clients: 4, min_participants: 4, completed_rounds: 0 };
    let downloads = strategy.configure_round(1, &[0, 1, 2, 3]).unwrap();
    assert_eq!(downloads[1].expert_ids, Some(vec![1, 2]));
    assert_eq!(downloads[0].adapter["state_proj.experts.lora_a"].shape[0], 2);
    let records =
        run_rounds(&mut strategy, &mut transport, &engine, &mut NoArtifacts, |_, _, _| Ok(())).unwrap();
    assert_eq!(records[0].participants.len(), 4);
    assert!(matches!(strategy.deployment().server.kind, AdapterKind::Experts { experts: 4, .. }));
}

fn within(got: f64, want: f64, tol: f64) -> bool {
    ((got - want) / want).abs() <= tol
}

/// Paper, Table 3 (InternVLA-A1-3B, r = 16, plus the shared action head).
#[test]
fn comm_accounting_reproduces_table_3() {
    let model = ModelConfig::preset("internvla-a1-3b").unwrap();
    let lora = LoraConfig::default();
    let fedavg = resources(&model, Method::FedAvg, &lora, 8, 4);
    assert!(
        within(fedavg.trainable_client_params as f64, 40.85e6, 0.005),
        "{}",
        fedavg.trainable_client_params
    );
    assert!(within(fedavg.mib_per_round, 311.63, 0.005), "{}", fedavg.mib_per_round);
    assert_eq!(
        resources(&model, Method::MosaicFardPcea, &lora, 8, 4).trainable_client_params,
        fedavg.trainable_client_params
    );
    let fedmoe = resources(&model, Method::FedMoe, &lora, 8, 4);
    assert!(
        within(fedmoe.trainable_client_params as f64, 158.11e6, 0.005),
        "{}",
        fedmoe.trainable_client_params
    );
    assert!(within(fedmoe.mib_per_round, 1206.28, 0.005), "{}", fedmoe.mib_per_round);
    let fedvla = resources(&model, Method::FedVla, &lora, 8, 4);
    assert!(
        within(fedvla.trainable_client_params as f64, 312.93e6, 0.005),
        "{}",
        fedvla.trainable_client_params
    );
    assert_eq!(resources(&model, Method::Centralized, &lora, 8, 4).mib_per_round, 0.0);
}

/// FedAvg: factors averaged separately, weighted by n_k (hand-computed).
#[test]
fn fedavg_weights_factors_by_client_frames() {
    use robofl_federation::strategy::weighted_average;
    let mut a = TensorMap::new();
    a.insert("m.lora.lora_a".into(), HostTensor::new(vec![2], vec![1.0, 4.0]));
    let mut b = TensorMap::new();
    b.insert("m.lora.lora_a".into(), HostTensor::new(vec![2], vec![3.0, -2.0]));
    // weights 1 : 3 → (1·1 + 3·3) / 4 = 2.5, (1·4 + 3·(−2)) / 4 = −0.5
    let avg = weighted_average(&[(&a, 10.0), (&b, 30.0)]);
    assert_eq!(avg["m.lora.lora_a"].data, vec![2.5, -0.5]);
}

/// A federation stopped after round 1 and rebuilt from its saved state (strategy and
/// every client through files) ends with the same bits as one that never stopped, for
/// each strategy; a client's state refuses to load into another client.
#[test]
fn a_run_resumed_from_saved_state_matches_an_uninterrupted_one() {
    use robofl_federation::state::StateBlob;
    let (base, client_demos, server_demos) = tiny_world();
    let make = |name: &str| -> Box<dyn Strategy> {
        match name {
            "fedavg" => Box::new(FedAvg::new(lora(), setup(&base, &server_demos, 2, 5)).unwrap()),
            "forgevla" => Box::new(FedAvg::forgevla(lora(), setup(&base, &server_demos, 2, 5)).unwrap()),
            "fedmoe" => Box::new(FedMoe::new(lora(), 4, 4, 2, 2, setup(&base, &server_demos, 2, 5)).unwrap()),
            _ => Box::new(mosaic(&base, &server_demos, true)),
        }
    };
    let engine =
        |completed_rounds| EngineConfig { rounds: 2, clients: 4, min_participants: 4, completed_rounds };
    let dir = tempfile::tempdir().unwrap();
    for name in ["fedavg", "forgevla", "fedmoe", "robofl"] {
        let mut whole = make(name);
        let mut transport = InMemoryTransport::new(clients(&base, &client_demos));
        run_rounds(whole.as_mut(), &mut transport, &engine(0), &mut NoArtifacts, |_, _, _| Ok(())).unwrap();

        let mut first = make(name);
        let mut transport = InMemoryTransport::new(clients(&base, &client_demos));
        let one = EngineConfig { rounds: 1, ..engine(0) };
        run_rounds(first.as_mut(), &mut transport, &one, &mut NoArtifacts, |_, s, t| {
            s.save_state().save(&dir.path().join("strategy.safetensors")).unwrap();
            for c in &t.clients {
                c.save_state().save(&dir.path().join(format!("client_{}.safetensors", c.id))).unwrap();
            }
            Ok(())
        })
        .unwrap();
        drop((first, transport));

        let mut resumed = make(name);
        resumed.restore_state(&StateBlob::load(&dir.path().join("strategy.safetensors")).unwrap()).unwrap();
        let mut fresh_clients = clients(&base, &client_demos);
        for c in fresh_clients.iter_mut() {
            let file = dir.path().join(format!("client_{}.safetensors", c.id));
            c.restore_state(&StateBlob::load(&file).unwrap()).unwrap();
        }
        let wrong = StateBlob::load(&dir.path().join("client_0.safetensors")).unwrap();
        let err = fresh_clients[1].restore_state(&wrong).unwrap_err().to_string();
        assert!(err.contains("client_0.safetensors") && err.contains("client 0"), "{err}");
        let mut transport = InMemoryTransport::new(fresh_clients);
        let records =
            run_rounds(resumed.as_mut(), &mut transport, &engine(1), &mut NoArtifacts, |_, _, _| Ok(()))
                .unwrap();
        assert_eq!(records.iter().map(|r| r.round).collect::<Vec<_>>(), vec![2], "{name}");
        let (a, b) = (whole.deployment(), resumed.deployment());
        assert_eq!(a.server.adapter, b.server.adapter, "{name}: resumed global adapter differs");
        assert_eq!(a.server.head, b.server.head, "{name}: resumed head differs");
        for (x, y) in a.clients.iter().zip(&b.clients) {
            assert_eq!(x.adapter, y.adapter, "{name}: resumed personalized adapter differs");
        }
        let other = if name == "fedavg" { "fedmoe" } else { "fedavg" };
        let err = make(other)
            .restore_state(&StateBlob::load(&dir.path().join("strategy.safetensors")).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("strategy.safetensors") && err.contains(name), "{err}");
    }
}

/// A saved state whose adapter kind is impossible (top-k above the bank's experts) is
/// refused with an error naming the file and the entry, not a panic in the router.
#[test]
fn a_state_with_an_impossible_adapter_kind_is_refused() {
    use robofl_federation::state::StateBlob;
    let (base, client_demos, server_demos) = tiny_world();
    let mut strategy = mosaic(&base, &server_demos, true);
    let mut transport = InMemoryTransport::new(clients(&base, &client_demos));
    let one = EngineConfig { rounds: 1, clients: 4, min_participants: 4, completed_rounds: 0 };
    run_rounds(&mut strategy, &mut transport, &one, &mut NoArtifacts, |_, _, _| Ok(())).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("strategy.safetensors");
    let mut blob = strategy.save_state();
    let kind = blob.meta.get("server.kind").expect("the server learner's kind is saved").clone();
    assert!(kind.contains("\"top_k\":2"), "{kind}");
    blob.put_meta("server.kind", kind.replace("\"top_k\":2", "\"top_k\":99"));
    blob.save(&file).unwrap();
    let err = mosaic(&base, &server_demos, true).restore_state(&StateBlob::load(&file).unwrap()).unwrap_err();
    let err = err.to_string();
    assert!(
        err.contains("strategy.safetensors") && err.contains("server.kind") && err.contains("99"),
        "{err}"
    );
}

/// FedVLA-style expert-driven aggregation: every client holds the whole dual-gated bank;
/// expert e (factors and threshold) becomes Σ_k u_ke n_k θ_ke / Σ_k u_ke n_k with u_ke
/// client k's activation frequency of e, router rows the frame-weighted mean.
#[test]
fn fedvla_weights_each_expert_by_its_clients_activation_frequency() {
    use robofl_federation::messages::{ClientMetrics, Upload};
    let (base, _, server_demos) = tiny_world();
    let mut strategy = FedMoe::fedvla(lora(), 2, 2, 2, setup(&base, &server_demos, 0, 0)).unwrap();
    let downloads = strategy.configure_round(1, &[0, 1]).unwrap();
    assert_eq!(downloads[1].expert_ids, Some(vec![0, 1]), "every client trains every expert");
    let filled = |value: f32, client: usize, frames: usize, usage: Vec<f64>| {
        let d = &downloads[client];
        let fill = |m: &TensorMap| -> TensorMap {
            m.iter()
                .map(|(k, t)| (k.clone(), HostTensor::new(t.shape.clone(), vec![value; t.data.len()])))
                .collect()
        };
        Upload {
            round: 1,
            client,
            adapter: fill(&d.adapter),
            head: fill(&d.head),
            frames,
            expert_usage: Some(usage),
            metrics: ClientMetrics::default(),
        }
    };
    let uploads = [filled(1.0, 0, 10, vec![0.75, 0.25]), filled(3.0, 1, 30, vec![0.25, 0.75])];
    strategy.aggregate(1, &uploads, &mut NoArtifacts).unwrap();
    let bank = strategy.deployment().server.adapter;
    let a = &bank["layers.0.act.mlp.up_proj.experts.lora_a"];
    let n = a.data.len() / 2;
    // expert 0: (0.75·10·1 + 0.25·30·3) / (7.5 + 7.5) = 2.0; expert 1: (2.5 + 67.5) / 25 = 2.8
    assert!(a.data[..n].iter().all(|v| (v - 2.0).abs() < 1e-6), "{}", a.data[0]);
    assert!(a.data[n..].iter().all(|v| (v - 2.8).abs() < 1e-6), "{}", a.data[n]);
    let router = &bank["layers.0.act.mlp.up_proj.experts.router.weight"];
    assert!(router.data.iter().all(|v| (v - 2.5).abs() < 1e-6), "(10·1 + 30·3) / 40 = 2.5");
    // The dual gate's thresholds belong to their experts: weighted like the factors.
    let gate = &bank["layers.0.act.mlp.up_proj.experts.router.expert_gate"];
    assert_eq!(gate.shape, vec![2]);
    assert!((gate.data[0] - 2.0).abs() < 1e-6 && (gate.data[1] - 2.8).abs() < 1e-6, "{:?}", gate.data);
    assert_eq!(strategy.name(), "fedvla");
    let kind = &strategy.deployment().server.kind;
    assert!(matches!(kind, AdapterKind::Experts { gating: Gating::Dual, .. }), "{kind:?}");
}

/// A second upload from the same client in one round (a replay, or a retry with other
/// weights) is rejected with its reason; the first one stands and the round goes on.
#[test]
fn a_replayed_upload_is_rejected_and_the_first_one_stands() {
    use robofl_federation::engine::{PeerFailure, Transport};
    use robofl_federation::messages::Upload;
    struct Replaying(InMemoryTransport);
    impl Transport for Replaying {
        fn exchange(&mut self, downloads: &[Download]) -> Vec<Result<Upload, PeerFailure>> {
            let mut results = self.0.exchange(downloads);
            let mut replay = results[0].as_ref().unwrap().clone();
            for t in replay.adapter.values_mut() {
                t.data.iter_mut().for_each(|v| *v = 7.0);
            }
            results.push(Ok(replay));
            results
        }
    }
    let (base, client_demos, server_demos) = tiny_world();
    let mut strategy = FedAvg::new(lora(), setup(&base, &server_demos, 0, 0)).unwrap();
    let mut transport = Replaying(InMemoryTransport::new(clients(&base, &client_demos[..2])));
    let engine = EngineConfig { rounds: 1, clients: 2, min_participants: 2, completed_rounds: 0 };
    let records =
        run_rounds(&mut strategy, &mut transport, &engine, &mut NoArtifacts, |_, _, _| Ok(())).unwrap();
    assert_eq!(records[0].participants, vec![0, 1]);
    assert_eq!(records[0].rejected.len(), 1);
    assert!(records[0].rejected[0].reason.contains("second upload"), "{:?}", records[0].rejected);
    let global = strategy.deployment().server.adapter;
    assert!(
        global.values().all(|t| t.data.iter().all(|&v| v != 7.0)),
        "the replay never reached the average"
    );
}
