//! InternVLA-A1-3B at its real size on this machine, with random weights in upstream's
//! naming: checkpoint check, model build, load, one inference call (prefix and generation
//! tokens once, then 10 Euler steps of the action path) and one LoRA training step
//! (r = 16 on every adapted module, action head trainable, AdamW), with peak memory.
//!
//!     python3 bench/internvla/make_random_checkpoint.py /tmp/internvla-a1-3b-random
//!     ROBOFL_INTERNVLA_CHECKPOINT=/tmp/internvla-a1-3b-random \
//!         cargo bench -p robofl-model --bench internvla_real_size
//!
//! Inputs are one sample in upstream's layout: three camera views whose 224 × 224 frames
//! the Qwen3-VL processor resizes to 256 × 256 (16 × 16 patches, 64 merged tokens each), a
//! 48-token prompt, Cosmos latents of 3 views × 2 frames (inference) or 3 frames
//! (training, with the future frame) encoded from 224 × 224 frames, a 50-step chunk of 32
//! action dims. Not a test; asserts nothing.
//!
//! `ROBOFL_INTERNVLA_BASE_STORAGE=bf16` keeps the bf16 projection matrices and token table
//! in bf16 (see `checkpoint::BaseStorage`); `f32`, the default, widens everything.
//! `ROBOFL_INTERNVLA_PART=inference` or `training` runs one half, so each half's peak
//! memory is its own (peak RSS never goes down within a process).

use std::path::PathBuf;
use std::time::Instant;

use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{AdapterKind, ForwardContext, LoraConfig};
use robofl_model::flow_matching::sample_noise;
use robofl_model::internvla::checkpoint::BaseStorage;
use robofl_model::internvla::{checkpoint, InternVlaA1, Observation};
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::{ModelConfig, TrainScope};

fn peak_rss_gib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kib: f64 = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN);
    kib / (1024.0 * 1024.0)
}

fn observation(config: &ModelConfig, rng: &mut ChaCha8Rng, device: &Device) -> Observation {
    let backbone = config.backbone.as_ref().unwrap();
    let (views, grid, text) = (3, 16, config.max_instruction_tokens);
    let merged = (grid / 2) * (grid / 2);
    let mut tokens = Vec::new();
    for _ in 0..views {
        tokens.push(backbone.vision_start_token_id as i64);
        tokens.extend(std::iter::repeat_n(backbone.image_token_id as i64, merged));
        tokens.push(backbone.vision_end_token_id as i64);
    }
    tokens.extend((0..text).map(|_| rng.gen_range(0..150_000)));
    let patches = views * grid * grid;
    Observation {
        pixel_values: sample_noise([patches, backbone.vision.patch_values()], rng, device),
        image_grids: vec![[1, grid, grid]; views],
        lang_masks: vec![vec![true; tokens.len()]],
        lang_tokens: vec![tokens],
        view_masks: vec![vec![true; views]],
        gen_latents: Tensor::zeros([1, views, 3, config.latent_dim, 32, 32], device),
        state: sample_noise([1, config.state_dim], rng, device),
    }
}

fn main() {
    let dir = PathBuf::from(
        std::env::var("ROBOFL_INTERNVLA_CHECKPOINT").unwrap_or_else(|_| "/tmp/internvla-a1-3b-random".into()),
    );
    let storage: BaseStorage = std::env::var("ROBOFL_INTERNVLA_BASE_STORAGE")
        .unwrap_or_else(|_| "f32".into())
        .parse()
        .unwrap_or_else(|e| panic!("ROBOFL_INTERNVLA_BASE_STORAGE: {e}"));
    let part = std::env::var("ROBOFL_INTERNVLA_PART").unwrap_or_else(|_| "both".into());
    let (inference, training) = match part.as_str() {
        "both" => (true, true),
        "inference" => (true, false),
        "training" => (false, true),
        other => panic!("ROBOFL_INTERNVLA_PART: '{other}' is none of both, inference, training"),
    };
    println!("base storage {}", storage.name());
    let config = ModelConfig::preset("internvla-a1-3b").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let chunk = [1, config.chunk_size, config.action_dim];

    let start = Instant::now();
    checkpoint::check(&config, &dir).unwrap_or_else(|e| panic!("{e}"));
    println!("check (headers only)            {:>8.2} s", start.elapsed().as_secs_f64());

    if inference {
        let device = robofl_model::default_device();
        let start = Instant::now();
        let model = InternVlaA1::new(&config, &AdapterKind::None, 0, &device).unwrap();
        println!("build (zero placeholders)       {:>8.2} s", start.elapsed().as_secs_f64());
        let start = Instant::now();
        let model = checkpoint::load_stored(model, &dir, storage).unwrap();
        println!(
            "load bf16 shards                {:>8.2} s   peak RSS {:.2} GiB",
            start.elapsed().as_secs_f64(),
            peak_rss_gib()
        );
        let mut obs = observation(&config, &mut rng, &device);
        let mut ctx = ForwardContext::eval();
        for call in 1..=2 {
            let frames: Tensor<6> = sample_noise([1, 3, 2, 3, 224, 224], &mut rng, &device).clamp(0.0, 1.0);
            let start = Instant::now();
            obs.gen_latents = model.cosmos_latents(frames).unwrap();
            let _ = obs.gen_latents.clone().into_data();
            println!("Cosmos encode (3 views × 2 frames) {:>8.2} s", start.elapsed().as_secs_f64());
            let noise: Tensor<3> = sample_noise(chunk, &mut rng, &device);
            let start = Instant::now();
            let sampled = model.sample_actions(&obs, noise, config.inference_steps, &mut ctx).unwrap();
            let _ = sampled.actions.into_data();
            println!(
                "inference call {call} (prefix + 10 steps) {:>8.2} s   peak RSS {:.2} GiB",
                start.elapsed().as_secs_f64(),
                peak_rss_gib()
            );
        }
    }

    if !training {
        return;
    }
    let device = robofl_model::default_device().autodiff();
    let kind = AdapterKind::Lora(LoraConfig::default());
    let model = InternVlaA1::new(&config, &kind, 0, &device).unwrap();
    let model =
        checkpoint::load_stored(model, &dir, storage).unwrap().with_scope(TrainScope::AdaptersAndHead);
    let mut obs = observation(&config, &mut rng, &device);
    let frames: Tensor<6> = sample_noise([1, 3, 3, 3, 224, 224], &mut rng, &device).clamp(0.0, 1.0);
    obs.gen_latents = model.cosmos_latents(frames).unwrap().detach();
    let mut optimizer = AdamW::new(OptimConfig::default());
    let mut model = model;
    for step in 1..=2 {
        let actions: Tensor<3> = sample_noise(chunk, &mut rng, &device);
        let noise: Tensor<3> = sample_noise(chunk, &mut rng, &device);
        let start = Instant::now();
        let mut ctx = ForwardContext::train(step);
        let pass = model.training_pass(&obs, actions, noise, &[0.5], &mut ctx).unwrap();
        let loss = model.loss(&pass, config.action_dim);
        let forward = start.elapsed().as_secs_f64();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optimizer.step(model, grads).0;
        println!(
            "LoRA r=16 step {step} (fwd {forward:.1} s)    {:>8.2} s   peak RSS {:.2} GiB",
            start.elapsed().as_secs_f64(),
            peak_rss_gib()
        );
    }
}
