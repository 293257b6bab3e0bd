//! Timing of the tiny preset on this machine: one training step (frames, batch
//! preparation, forward, backward, clipping, AdamW) for full pretraining and for LoRA on a
//! frozen base, and one inference call (prefix once + 10 Euler steps), each with the
//! default two shards (both cores) and with one. Run:
//! `cargo bench -p robofl-model --bench train_step`. Reports medians over repeated steps;
//! not a test, asserts nothing.

use std::time::Instant;

use burn::tensor::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{AdapterKind, LoraConfig};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_data::TrainingFrame;
use robofl_model::batch::Batcher;
use robofl_model::data_parallel::{self, DEFAULT_SHARDS};
use robofl_model::flow_matching::sample_noise;
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::trainer::{train, FlowMatchingOnly, FrameLoader, TrainConfig};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let config = ModelConfig::preset("tiny").unwrap();
    let spec = config.frame_spec().unwrap();
    let batcher = Batcher::new(&config, ACTION_DIM);
    let suite = TaskSuite::builtin();
    let tasks: Vec<usize> = (0..suite.len()).collect();
    let demos = collect_demonstrations(&suite, &tasks, 4, 0, 0.0);
    let batch_size = 32;
    let reps = 30;
    println!("tiny preset, batch {batch_size}, medians of {reps} steps after 3 warm-up steps");

    let cases = [
        ("pretrain step (all weights)", AdapterKind::None, TrainScope::Full),
        (
            "LoRA r=16 step (frozen base)",
            AdapterKind::Lora(LoraConfig::default()),
            TrainScope::AdaptersAndHead,
        ),
    ];
    for ((label, kind, scope), shards) in cases.iter().flat_map(|c| [(c, DEFAULT_SHARDS), (c, 1)]) {
        let device = Device::flex().autodiff();
        let mut model = WorldActionModel::new(&config, kind, 0, &device).with_scope(*scope);
        let mut loader = FrameLoader::new(demos.as_slice(), spec.clone(), 0);
        let mut opt = AdamW::new(OptimConfig::default());
        let one = TrainConfig { shards, ..TrainConfig::new(1, batch_size, 0) };
        let mut times = Vec::new();
        for i in 0..reps + 3 {
            let start = Instant::now();
            model = train(model, &mut loader, &batcher, &mut opt, &one, &mut FlowMatchingOnly, |_| {}).0;
            if i >= 3 {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!("{label:<34} {shards} shard(s) {:>8.1} ms", median(times));
    }

    let device = Device::flex();
    let model = WorldActionModel::new(&config, &AdapterKind::Lora(LoraConfig::default()), 0, &device);
    let mut loader = FrameLoader::new(demos.as_slice(), spec, 1);
    let frames = loader.next_batch(batch_size);
    let refs: Vec<&TrainingFrame> = frames.iter().collect();
    let batch = batcher.training(&refs, &device);
    for shards in [DEFAULT_SHARDS, 1] {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut times = Vec::new();
        for i in 0..reps + 3 {
            let noise = sample_noise([batch_size, config.chunk_size, config.action_dim], &mut rng, &device);
            let start = Instant::now();
            let _ = data_parallel::sample_actions(&model, &batch.obs, noise, shards).into_data();
            if i >= 3 {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!("{:<34} {shards} shard(s) {:>8.1} ms", "sample chunk (prefix + 10 Euler)", median(times));
    }
}
