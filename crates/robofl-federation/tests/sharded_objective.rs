//! The MoSAIC objective on a batch in shards (`robofl_model::data_parallel`): the
//! shards' shares of `L_aux` and `L_FARD` add up to the whole batch's, so the summed
//! gradient, the logged terms and the PCEA evidence equal one forward over the whole batch.

use std::collections::BTreeMap;

use burn::tensor::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robofl_adapters::pcea::Evidence;
use robofl_adapters::{tensor_store, AdapterKind, ExpertMixing, Gating, HostTensor, LoraConfig, TensorMap};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_data::TrainingFrame;
use robofl_federation::objective::{RoutedObjective, RoutingStats};
use robofl_model::batch::Batcher;
use robofl_model::data_parallel::{self, ShardedBatch};
use robofl_model::model::FlowDraws;
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{what}: {a} vs {b}");
}

#[test]
fn routed_objective_shares_add_up_to_the_whole_batch() {
    let config = ModelConfig::preset("tiny").unwrap();
    let spec = config.frame_spec().unwrap();
    let batcher = Batcher::new(&config, ACTION_DIM);
    let suite = TaskSuite::builtin();
    let demos = collect_demonstrations(&suite, &[0, 5, 9, 14], 1, 2, 0.0);
    let frames: Vec<TrainingFrame> =
        demos.iter().flat_map(|d| [spec.frame(d, 0), spec.frame(d, d.len() - 2)]).collect();
    let refs: Vec<&TrainingFrame> = frames.iter().collect();
    let d = Device::flex().autodiff();
    let lora = LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 };
    let kind =
        AdapterKind::Experts { lora, experts: 4, top_k: 2, gating: Gating::default(), router_context: 0 };
    let model = WorldActionModel::new(&config, &kind, 3, &d);
    // Non-zero expert factors, so that routing changes the velocity too.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut factors = TensorMap::new();
    for (key, t) in tensor_store::collect(&model, |p| p.ends_with("lora_b")) {
        let values = (0..t.numel()).map(|_| rng.gen_range(-0.1f32..0.1)).collect();
        factors.insert(key, HostTensor::new(t.shape.clone(), values));
    }
    let model = tensor_store::apply(model, &factors, |p| p.ends_with("lora_b"))
        .unwrap()
        .with_scope(TrainScope::AdaptersAndHead);
    let draws = FlowDraws::draw(frames.len(), config.chunk_size * config.action_dim, &mut rng);
    let run = |shards: usize| {
        let mut objective = RoutedObjective {
            lambda_aux: 0.5,
            lambda_fard: 0.5,
            top_k: 2,
            chunk: config.chunk_size,
            evidence: Some(Evidence::new(4)),
            usage: Some((vec![0.0; 4], 0)),
            routing: Some(RoutingStats::default()),
        };
        let batch = ShardedBatch::new(&batcher, &refs, shards, &d);
        let step = data_parallel::forward(&model, &batch, &draws, 1, ExpertMixing::Routed, &mut objective);
        let (losses, terms) = (step.losses, step.terms.clone());
        let grads = data_parallel::host_gradients(&model, &step.backward(&model));
        (losses, terms, grads, objective)
    };
    let (want_losses, want_terms, want_grads, want) = run(1);
    assert!(want_terms["aux"] > 0.5 && want_terms["fard"] > 0.0, "{want_terms:?}");
    for shards in [2, 3] {
        let (losses, terms, grads, got) = run(shards);
        close(losses.total, want_losses.total, "loss");
        for (name, value) in &want_terms {
            close(terms[name], *value, name);
        }
        assert_eq!(grads.len(), want_grads.len());
        for (g, w) in grads.iter().flatten().zip(want_grads.iter().flatten()) {
            assert!((g - w).abs() <= 1e-5 + 1e-4 * w.abs(), "{shards} shards: gradient {g} vs {w}");
        }
        let (evidence, want_evidence) = (got.evidence.unwrap(), want.evidence.clone().unwrap());
        assert_eq!(
            evidence.triplets.keys().collect::<Vec<_>>(),
            want_evidence.triplets.keys().collect::<Vec<_>>()
        );
        for (name, e) in &evidence.triplets {
            let w = &want_evidence.triplets[name];
            assert_eq!(e.samples, w.samples, "{name}");
            for (a, b) in e.sums.iter().zip(&w.sums) {
                close(*a, *b, name);
            }
        }
        let (usage, want_usage) = (got.usage.unwrap(), want.usage.clone().unwrap());
        for (a, b) in usage.0.iter().zip(&want_usage.0) {
            close(*a, *b, "usage");
        }
        let summary: BTreeMap<_, _> = got.routing.unwrap().summary();
        for (group, (u, h)) in want.routing.clone().unwrap().summary() {
            close(summary[&group].1, h, &group);
            for (a, b) in summary[&group].0.iter().zip(&u) {
                close(*a, *b, &group);
            }
        }
    }
}
