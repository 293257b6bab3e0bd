//! Data parallelism over shards of a batch (`robofl_model::data_parallel`): the shards'
//! summed gradient is the whole batch's gradient, the result depends on the shard count
//! and never on the thread count, and sharded sampling stacks to one call's chunk.

mod common;

use burn::optim::GradientsParams;
use burn::tensor::Device;
use common::{fixture, values};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{tensor_store, AdapterKind, ExpertMixing, ForwardContext, LoraConfig};
use robofl_data::TrainingFrame;
use robofl_model::data_parallel::{self, ShardedBatch};
use robofl_model::flow_matching::sample_noise;
use robofl_model::model::FlowDraws;
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::trainer::{train, FlowMatchingOnly, FrameLoader, TrainConfig};
use robofl_model::TrainScope;

fn eight_frames() -> (common::Fixture, Vec<TrainingFrame>) {
    let f = fixture();
    // Two frames of each demonstration, steps whose chunks run past the end (padding).
    let frames = f.demos.iter().flat_map(|d| [f.spec.frame(d, 1), f.spec.frame(d, d.len() - 2)]).collect();
    (f, frames)
}

/// Without dropout, the shards' summed gradient and losses are the whole batch's, for
/// all weights (pretraining) and for LoRA factors, with 2 and 3 (unequal) shards.
#[test]
fn summed_shard_gradients_equal_the_whole_batch_gradient() {
    let (f, frames) = eight_frames();
    let refs: Vec<&TrainingFrame> = frames.iter().collect();
    let d = Device::flex().autodiff();
    let lora = AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 });
    for (kind, scope) in [(AdapterKind::None, TrainScope::Full), (lora, TrainScope::AdaptersAndHead)] {
        let model = f.model(&kind, &d).with_scope(scope);
        let whole = f.batcher.training(&refs, &d);
        let [n, h, a] = whole.actions.dims();
        let draws = FlowDraws::draw(n, h * a, &mut ChaCha8Rng::seed_from_u64(3));
        let losses = model.loss_on(&whole, &draws, None, &mut ForwardContext::train(9));
        let want_loss = losses.total.clone().into_scalar::<f32>() as f64;
        let want = data_parallel::host_gradients(
            &model,
            &GradientsParams::from_grads(losses.total.backward(), &model),
        );
        assert!(want.len() > 4, "{} gradients", want.len());
        for shards in [2, 3] {
            let batch = ShardedBatch::new(&f.batcher, &refs, shards, &d);
            assert_eq!(batch.shards.len(), shards);
            let step = data_parallel::forward(
                &model,
                &batch,
                &draws,
                9,
                ExpertMixing::Routed,
                &mut FlowMatchingOnly,
            );
            assert!((step.losses.total - want_loss).abs() < 1e-5 * want_loss.abs().max(1.0));
            let got = data_parallel::host_gradients(&model, &step.backward(&model));
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
                assert!((g - w).abs() <= 1e-5 + 1e-4 * w.abs(), "{shards} shards: {g} vs {w}");
            }
        }
    }
}

/// With dropout on, training with 2 shards on a one-thread pool and on a two-thread pool
/// gives the same bits; a different shard count gives other (valid) numbers.
#[test]
fn the_shard_count_not_the_thread_count_fixes_the_result() {
    let f = fixture();
    let run = |shards: usize, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let d = Device::flex().autodiff();
            let kind = AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.1 });
            let model = f.model(&kind, &d).with_scope(TrainScope::AdaptersAndHead);
            let mut loader = FrameLoader::new(f.demos.as_slice(), f.spec.clone(), 4);
            let mut opt = AdamW::new(OptimConfig::default());
            let config = TrainConfig { shards, ..TrainConfig::new(3, 4, 4) };
            let (model, logs) =
                train(model, &mut loader, &f.batcher, &mut opt, &config, &mut FlowMatchingOnly, |_| {});
            assert!(logs.unwrap().iter().all(|l| l.loss.is_finite()));
            tensor_store::collect(&model, |p| p.contains(".lora."))
        })
    };
    let two = run(2, 2);
    assert_eq!(two, run(2, 1));
    assert_ne!(two, run(1, 2));
}

/// Sharded sampling stacks to the chunk of one call over the whole batch.
#[test]
fn sharded_sampling_equals_one_call() {
    let (f, frames) = eight_frames();
    let d = Device::flex();
    let model = f.model(&AdapterKind::Lora(LoraConfig::default()), &d);
    let batch = f.batch(&frames, &d);
    let [n, h, a] = batch.actions.dims();
    let x1 = sample_noise([n, h, a], &mut ChaCha8Rng::seed_from_u64(1), &d);
    let want = values(model.sample_actions(&batch.obs, x1.clone(), &mut ForwardContext::eval()));
    for shards in [1, 3, 8, 20] {
        let got = values(data_parallel::sample_actions(&model, &batch.obs, x1.clone(), shards));
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5, "{shards} shards: {g} vs {w}");
        }
    }
}
