//! The Rust side of the side-by-side PyTorch benchmark (`bench/torch/`).
//!
//! `torch_parity export DIR` writes one safetensors file per case (`pretrain`, `lora`,
//! `experts`): every weight of the tiny preset under `weight.<module path>`, one training
//! batch of 32 built-in-suite frames under `batch.*`, the flow times and noise, and what
//! this model computes from them (velocity, future latents, both losses, a sampled chunk
//! from `batch.x1`) under `expected.*`. LoRA factors `lora_b` are drawn non-zero so the
//! adapters change the outputs.
//!
//! `torch_parity time CASE REPS` times one case on the same batch — a training step
//! (forward, `L_action + λ_gen L_gen`, backward, clipping, AdamW) or `sample` (prefix once
//! + 10 Euler steps) — and prints one JSON line: the median milliseconds over REPS steps
//!   after 3 warm-up steps, and the process's peak resident memory.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use burn::tensor::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{
    tensor_store, AdapterKind, ExpertMixing, ForwardContext, HostTensor, LoraConfig, TensorMap,
};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_data::TrainingFrame;
use robofl_model::batch::{Batcher, TrainingBatch};
use robofl_model::data_parallel::{self, ShardedBatch, DEFAULT_SHARDS};
use robofl_model::flow_matching::{interpolate, masked_mse, sample_noise, sample_time};
use robofl_model::model::FlowDraws;
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::trainer::{FlowMatchingOnly, FrameLoader};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

const BATCH: usize = 32;
const CASES: [&str; 3] = ["pretrain", "lora", "experts"];

fn kind_of(case: &str) -> Option<(AdapterKind, TrainScope)> {
    let lora = LoraConfig::default();
    Some(match case {
        "pretrain" => (AdapterKind::None, TrainScope::Full),
        "lora" => (AdapterKind::Lora(lora), TrainScope::AdaptersAndHead),
        "experts" => (
            AdapterKind::Experts {
                lora,
                experts: 8,
                top_k: 2,
                gating: Default::default(),
                router_context: 0,
            },
            TrainScope::AdaptersAndHead,
        ),
        _ => return None,
    })
}

fn frames(config: &ModelConfig) -> Vec<TrainingFrame> {
    let suite = TaskSuite::builtin();
    let tasks: Vec<usize> = (0..suite.len()).collect();
    let demos = collect_demonstrations(&suite, &tasks, 4, 0, 0.0);
    let spec = config.frame_spec().expect("the tiny preset renders the built-in suite");
    FrameLoader::new(demos.as_slice(), spec, 1).next_batch(BATCH)
}

fn batch(config: &ModelConfig, device: &Device) -> TrainingBatch {
    let frames = frames(config);
    let refs: Vec<&TrainingFrame> = frames.iter().collect();
    Batcher::new(config, ACTION_DIM).training(&refs, device)
}

/// The case's model: fresh weights, with every `lora_b` drawn from ±0.05 so that the
/// adapters contribute (they start at zero).
fn model(config: &ModelConfig, kind: &AdapterKind, device: &Device) -> WorldActionModel {
    let model = WorldActionModel::new(config, kind, 0, device);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut factors = TensorMap::new();
    for (key, t) in tensor_store::collect(&model, |p| p.ends_with("lora_b")) {
        let values = (0..t.numel()).map(|_| rng.gen_range(-0.05f32..0.05)).collect();
        factors.insert(key, HostTensor::new(t.shape.clone(), values));
    }
    tensor_store::apply(model, &factors, |p| p.ends_with("lora_b")).expect("the model's own shapes")
}

fn export(dir: PathBuf) {
    std::fs::create_dir_all(&dir).expect("output directory");
    let config = ModelConfig::preset("tiny").expect("tiny preset");
    let device = Device::flex();
    let b = batch(&config, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let [n, h, a] = b.actions.dims();
    let t = sample_time(n, &mut rng);
    let noise = sample_noise([n, h, a], &mut rng, &device);
    let x1 = sample_noise([n, h, a], &mut rng, &device);
    for case in CASES {
        let (kind, _) = kind_of(case).expect("known case");
        let m = model(&config, &kind, &device);
        let t_tensor = Tensor::<1>::from_floats(t.as_slice(), &device);
        let x_t = interpolate(b.actions.clone(), noise.clone(), t_tensor);
        let pred = m.forward(&b.obs, x_t, &t, &mut ForwardContext::eval());
        let action =
            masked_mse(pred.velocity.clone(), noise.clone() - b.actions.clone(), b.action_mask.clone());
        let gen = masked_mse(pred.future_latents.clone(), b.future_latents.clone(), b.future_mask.clone());
        let chunk = m.sample_actions(&b.obs, x1.clone(), &mut ForwardContext::eval());
        let mut out = TensorMap::new();
        for (key, w) in tensor_store::collect(&m, |_| true) {
            out.insert(format!("weight.{key}"), w);
        }
        let valid = |rows: &[Vec<bool>]| {
            let flat: Vec<f32> = rows.iter().flatten().map(|&v| if v { 1.0 } else { 0.0 }).collect();
            HostTensor::new(vec![rows.len(), rows[0].len()], flat)
        };
        let entries: [(&str, HostTensor); 10] = [
            ("batch.token_ids", HostTensor::from_tensor(&b.obs.token_ids.clone().float())),
            ("batch.patches", HostTensor::from_tensor(&b.obs.patches)),
            ("batch.gen_latents", HostTensor::from_tensor(&b.obs.gen_latents)),
            ("batch.state", HostTensor::from_tensor(&b.obs.state)),
            ("batch.actions", HostTensor::from_tensor(&b.actions)),
            ("batch.action_mask", HostTensor::from_tensor(&b.action_mask)),
            ("batch.future_latents", HostTensor::from_tensor(&b.future_latents)),
            ("batch.future_mask", HostTensor::from_tensor(&b.future_mask)),
            ("batch.noise", HostTensor::from_tensor(&noise)),
            ("batch.x1", HostTensor::from_tensor(&x1)),
        ];
        out.extend(entries.into_iter().map(|(k, v)| (k.to_string(), v)));
        out.insert("batch.und_valid".into(), valid(&b.obs.und_valid));
        out.insert("batch.gen_valid".into(), valid(&b.obs.gen_valid));
        out.insert("batch.t".into(), HostTensor::new(vec![n], t.clone()));
        out.insert("expected.velocity".into(), HostTensor::from_tensor(&pred.velocity));
        out.insert("expected.future_latents".into(), HostTensor::from_tensor(&pred.future_latents));
        out.insert("expected.loss_action".into(), HostTensor::from_tensor(&action));
        out.insert("expected.loss_gen".into(), HostTensor::from_tensor(&gen));
        out.insert("expected.chunk".into(), HostTensor::from_tensor(&chunk));
        let mut meta = BTreeMap::new();
        meta.insert("case".to_string(), case.to_string());
        meta.insert("adapter".to_string(), serde_json::to_string(&kind).expect("serializes"));
        meta.insert("model_config".to_string(), toml::to_string(&config).expect("serializes"));
        let file = dir.join(format!("{case}.safetensors"));
        tensor_store::save(&file, &out, &meta).expect("write the case");
        println!("wrote {}", file.display());
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(0.0);
    kb / 1024.0
}

fn time(case: &str, reps: usize, shards: usize) {
    let config = ModelConfig::preset("tiny").expect("tiny preset");
    let mut times = Vec::with_capacity(reps);
    if case == "sample" {
        let device = Device::flex();
        let b = batch(&config, &device);
        let (kind, _) = kind_of("lora").expect("known case");
        let m = model(&config, &kind, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for i in 0..reps + 3 {
            let x1 = sample_noise([BATCH, config.chunk_size, config.action_dim], &mut rng, &device);
            let start = Instant::now();
            let _ = data_parallel::sample_actions(&m, &b.obs, x1, shards).into_data();
            if i >= 3 {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    } else {
        let Some((kind, scope)) = kind_of(case) else {
            eprintln!("torch_parity: unknown case '{case}' (pretrain, lora, experts, sample)");
            std::process::exit(2);
        };
        let device = Device::flex().autodiff();
        let frames = frames(&config);
        let refs: Vec<&TrainingFrame> = frames.iter().collect();
        let b = ShardedBatch::new(&Batcher::new(&config, ACTION_DIM), &refs, shards, &device);
        let mut m = model(&config, &kind, &device).with_scope(scope);
        let mut optimizer = AdamW::new(OptimConfig { warmup_steps: 0, ..OptimConfig::default() });
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for i in 0..reps + 3 {
            let start = Instant::now();
            // The trainer's step (robofl_model::trainer::train) without its batch preparation.
            let dropout_seed: u64 = rng.gen();
            let draws = FlowDraws::draw(BATCH, config.chunk_size * config.action_dim, &mut rng);
            let grads = data_parallel::forward(
                &m,
                &b,
                &draws,
                dropout_seed,
                ExpertMixing::Routed,
                &mut FlowMatchingOnly,
            )
            .backward(&m);
            m = optimizer.step(m, grads).0;
            // The step is done when its weights are (the engine may defer work).
            let _ = m.action_out_proj.weight.val().into_data();
            if i >= 3 {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    println!(
        "{{\"case\": \"{case}\", \"median_ms\": {:.3}, \"peak_rss_mib\": {:.1}}}",
        median(times),
        peak_rss_mib()
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["export", dir] => export(PathBuf::from(dir)),
        ["time", case, reps] => match reps.parse::<usize>() {
            Ok(r) if r > 0 => time(case, r, DEFAULT_SHARDS),
            _ => {
                eprintln!("torch_parity: REPS '{reps}' is not a positive count");
                std::process::exit(2);
            }
        },
        ["time", case, reps, shards] => match (reps.parse::<usize>(), shards.parse::<usize>()) {
            (Ok(r), Ok(s)) if r > 0 && s > 0 => time(case, r, s),
            _ => {
                eprintln!("torch_parity: REPS '{reps}' and SHARDS '{shards}' must be positive counts");
                std::process::exit(2);
            }
        },
        _ => {
            eprintln!("usage: torch_parity export DIR | torch_parity time pretrain|lora|experts|sample REPS [SHARDS]");
            std::process::exit(2);
        }
    }
}
