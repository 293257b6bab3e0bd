//! Behaviour of the three-path model: masks, prefix caching, frozen base, flow-matching
//! training, checkpoints. Equation values: `tests/reference/equations.py`.

mod common;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use common::{assert_close, fixture, values};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{tensor_store, AdapterKind, ForwardContext, Gating, LoraConfig, ModulePath, Part};
use robofl_model::checkpoint;
use robofl_model::flow_matching::sample_noise;
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::trainer::{train, FlowMatchingOnly, FrameLoader, TrainConfig};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

fn lora() -> AdapterKind {
    AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 })
}

/// Segment outputs of the joint forward for inspection: velocity and generated latents.
fn predict(
    model: &WorldActionModel,
    batch: &robofl_model::batch::TrainingBatch,
    x_t: Tensor<3>,
) -> (Vec<f32>, Vec<f32>) {
    let mut ctx = ForwardContext::eval();
    let b = batch.obs.batch;
    let p = model.forward(&batch.obs, x_t, &vec![0.5; b], &mut ctx);
    (values(p.velocity), values(p.future_latents))
}

/// Block-causal mask: U and G never see state or action tokens, bit for bit.
#[test]
fn changing_action_tokens_leaves_und_and_gen_outputs_bit_identical() {
    let f = fixture();
    let d = Device::flex();
    let model = f.model(&lora(), &d);
    let batch = f.batch(&f.frames(), &d);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let [b, h, a] = batch.actions.dims();
    let (v1, g1) = predict(&model, &batch, sample_noise([b, h, a], &mut rng, &d));
    let (v2, g2) = predict(&model, &batch, sample_noise([b, h, a], &mut rng, &d));
    assert_eq!(g1, g2, "generation output changed with the action tokens");
    assert_ne!(v1, v2);
}

/// Actions attend to U: a different instruction word changes the action output.
#[test]
fn changing_an_und_token_changes_action_outputs() {
    let f = fixture();
    let d = Device::flex();
    let model = f.model(&lora(), &d);
    let frames = f.frames();
    let mut other = frames.clone();
    other[0].observation.instruction = "reach the blue marker".into();
    assert_ne!(other[0].observation.instruction, frames[0].observation.instruction);
    let x = Tensor::<3>::ones([frames.len(), f.config.chunk_size, f.config.action_dim], &d);
    let (v1, _) = predict(&model, &f.batch(&frames, &d), x.clone());
    let (v2, _) = predict(&model, &f.batch(&other, &d), x);
    let per = f.config.chunk_size * f.config.action_dim;
    assert_ne!(v1[..per], v2[..per], "sample 0 must change");
    assert_eq!(v1[per..], v2[per..], "other samples must not");
}

/// Padding masks: the content of padded positions (instruction padding, a masked view's
/// patches and latents) changes nothing.
#[test]
fn changing_a_padded_position_changes_nothing() {
    let f = fixture();
    let d = Device::flex();
    let model = f.model(&lora(), &d);
    let mut frames = f.frames();
    for fr in frames.iter_mut() {
        fr.observation.views[1] = None;
        fr.observation.past_views[1] = None;
        fr.future_views[1] = None;
    }
    let batch = f.batch(&frames, &d);
    let x = Tensor::<3>::ones([frames.len(), f.config.chunk_size, f.config.action_dim], &d);
    let (v1, g1) = predict(&model, &batch, x.clone());
    // Overwrite the padded content directly in the input tensors.
    let mut noisy = batch.clone();
    let l = f.config.max_instruction_tokens;
    let ids = values(noisy.obs.token_ids.clone().float());
    let mut ids: Vec<i64> = ids.iter().map(|&v| v as i64).collect();
    let mut padded = 0;
    for (s, valid) in batch.obs.und_valid.iter().enumerate() {
        for (i, ok) in valid.iter().take(l).enumerate() {
            if !ok {
                ids[s * l + i] = 42;
                padded += 1;
            }
        }
    }
    assert!(padded > 0, "the fixture must contain instruction padding");
    noisy.obs.token_ids = Tensor::from_data(burn::tensor::TensorData::new(ids, [frames.len(), l]), &d);
    let pv = f.config.patches_per_view();
    let shape = noisy.obs.patches.dims();
    let masked_view_patches = Tensor::<3>::ones([shape[0], pv, shape[2]], &d).mul_scalar(3.0);
    noisy.obs.patches =
        noisy.obs.patches.slice_assign([0..shape[0], pv..2 * pv, 0..shape[2]], masked_view_patches);
    let lv = f.config.latents_per_view();
    let gs = noisy.obs.gen_latents.dims();
    for frame in 0..2 {
        let start = frame * 2 * lv + lv;
        let junk = Tensor::<3>::ones([gs[0], lv, gs[2]], &d).mul_scalar(-7.0);
        noisy.obs.gen_latents =
            noisy.obs.gen_latents.slice_assign([0..gs[0], start..start + lv, 0..gs[2]], junk);
    }
    let (v2, g2) = predict(&model, &noisy, x);
    assert_eq!(v1, v2, "action output changed with padded content");
    // Generated latents of the masked view are not part of any loss; the valid view's are unchanged.
    let valid_latents = lv * f.config.latent_dim;
    for s in 0..frames.len() {
        let o = s * 2 * valid_latents;
        assert_eq!(g1[o..o + valid_latents], g2[o..o + valid_latents]);
    }
}

/// The prefix is encoded once per inference call; each Euler step runs the actions only,
/// and the cached path gives the joint forward's velocity.
#[test]
fn sampling_encodes_the_prefix_once_and_matches_the_joint_forward() {
    let f = fixture();
    let d = Device::flex();
    let model = f.model(&lora(), &d);
    let batch = f.batch(&f.frames(), &d);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let [b, h, a] = batch.actions.dims();
    let x = sample_noise([b, h, a], &mut rng, &d);
    let mut ctx = ForwardContext::eval();
    let chunk = model.sample_actions(&batch.obs, x.clone(), &mut ctx);
    assert_eq!(chunk.dims(), [b, h, a]);
    assert_eq!((ctx.prefix_passes, ctx.suffix_passes), (1, f.config.inference_steps));

    let mut ctx = ForwardContext::eval();
    let prefix = model.encode_prefix(&batch.obs, &mut ctx);
    let cached = values(model.velocity_with_prefix(&prefix, x.clone(), &vec![0.3; b], &mut ctx));
    let joint = values(model.forward(&batch.obs, x, &vec![0.3; b], &mut ctx).velocity);
    let want: Vec<f64> = joint.iter().map(|&v| v as f64).collect();
    assert_close(&cached, &want, 1e-4);
}

/// Paper: W⁰ is frozen; gradients reach only adapters and the shared action head.
#[test]
fn frozen_base_never_receives_gradients() {
    let f = fixture();
    let d = Device::flex().autodiff();
    let model = f.model(&lora(), &d).with_scope(TrainScope::AdaptersAndHead);
    let batch = f.batch(&f.frames(), &d);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut ctx = ForwardContext::train(1);
    let loss = model.loss(&batch, &mut rng, &mut ctx);
    let grads = loss.total.backward();
    let base = model.layers[0].act.self_attn.q_proj.base.weight.val();
    assert!(base.grad(&grads).is_none(), "frozen base weight got a gradient");
    assert!(model.und_token_embed.val().grad(&grads).is_none());
    let lora_b = model.layers[0].act.self_attn.q_proj.lora.as_ref().unwrap().lora_b.val();
    assert!(lora_b.grad(&grads).is_some(), "LoRA B must get a gradient");
    assert!(model.action_out_proj.weight.val().grad(&grads).is_some(), "action head trains");

    // After an optimizer step, every base tensor is bit-identical.
    let before = tensor_store::collect(&model, |p| p.contains(".base.") || p.starts_with("und_"));
    let grads = GradientsParams::from_grads(grads, &model);
    let (model, _) = AdamW::new(OptimConfig::default()).step(model, grads);
    let after = tensor_store::collect(&model, |p| p.contains(".base.") || p.starts_with("und_"));
    assert_eq!(before, after);
}

/// Training steps reduce the flow-matching loss on a fixed batch (behaviour, not timing).
#[test]
fn short_training_reduces_the_loss() {
    let f = fixture();
    let d = Device::flex().autodiff();
    let model = f.model(&AdapterKind::None, &d).with_scope(TrainScope::Full);
    let mut loader = FrameLoader::new(f.demos.as_slice(), f.spec.clone(), 0);
    let mut opt =
        AdamW::new(OptimConfig { lr: 3e-3, warmup_steps: 2, decay_steps: 40, ..Default::default() });
    let config = TrainConfig::new(40, 8, 0);
    let (_, logs) = train(model, &mut loader, &f.batcher, &mut opt, &config, &mut FlowMatchingOnly, |_| {});
    let logs = logs.unwrap();
    let first: f64 = logs[..5].iter().map(|l| l.action_loss).sum::<f64>() / 5.0;
    let last: f64 = logs[35..].iter().map(|l| l.action_loss).sum::<f64>() / 5.0;
    assert!(last < 0.8 * first, "loss {first} -> {last}");
    assert!(logs.iter().all(|l| l.loss.is_finite()));
}

/// A NaN learning rate or a NaN adapter scale stops training at its first step with an
/// error naming the step and the term, and leaves the weights as they were.
#[test]
fn training_stops_at_the_first_non_finite_value() {
    let f = fixture();
    let d = Device::flex().autodiff();
    let config = TrainConfig::new(5, 4, 0);
    let model = f.model(&AdapterKind::None, &d).with_scope(TrainScope::Full);
    let before = tensor_store::collect(&model, |_| true);
    let mut loader = FrameLoader::new(f.demos.as_slice(), f.spec.clone(), 0);
    let mut opt = AdamW::new(OptimConfig { lr: f64::NAN, ..Default::default() });
    let (model, logs) =
        train(model, &mut loader, &f.batcher, &mut opt, &config, &mut FlowMatchingOnly, |_| {});
    let err = logs.unwrap_err();
    assert_eq!((err.step, err.term.as_str()), (1, "learning rate"), "{err}");
    assert_eq!(tensor_store::collect(&model, |_| true), before, "a refused step changes nothing");

    let kind = AdapterKind::Lora(LoraConfig { rank: 2, alpha: f32::NAN, dropout: 0.0 });
    let model = f.model(&kind, &d).with_scope(TrainScope::AdaptersAndHead);
    let mut opt = AdamW::new(OptimConfig::default());
    let (_, logs) = train(model, &mut loader, &f.batcher, &mut opt, &config, &mut FlowMatchingOnly, |_| {});
    let err = logs.unwrap_err().to_string();
    assert!(err.contains("step 1") && err.contains("loss is NaN"), "{err}");
}

/// Same config and seed give the same trained adapter bits.
#[test]
fn training_is_deterministic_by_seed() {
    let f = fixture();
    let run = |seed: u64| {
        let d = Device::flex().autodiff();
        let kind = AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.05 });
        let model = f.model(&kind, &d).with_scope(TrainScope::AdaptersAndHead);
        let mut loader = FrameLoader::new(f.demos.as_slice(), f.spec.clone(), seed);
        let mut opt = AdamW::new(OptimConfig::default());
        let config = TrainConfig::new(3, 4, seed);
        let (model, _) =
            train(model, &mut loader, &f.batcher, &mut opt, &config, &mut FlowMatchingOnly, |_| {});
        tensor_store::collect(&model, |p| p.contains(".lora."))
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}

#[test]
fn checkpoints_round_trip_base_adapter_and_optimizer() {
    let f = fixture();
    let d = Device::flex().autodiff();
    let kind = lora();
    let model =
        f.model(&AdapterKind::None, &d).with_adapters(&kind, 3).with_scope(TrainScope::AdaptersAndHead);
    let mut loader = FrameLoader::new(f.demos.as_slice(), f.spec.clone(), 0);
    let mut opt = AdamW::new(OptimConfig::default());
    let (model, _) = train(
        model,
        &mut loader,
        &f.batcher,
        &mut opt,
        &TrainConfig::new(2, 4, 0),
        &mut FlowMatchingOnly,
        |_| {},
    );
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save_base(&dir.path().join("base.safetensors"), &model).unwrap();
    checkpoint::save_adapter(&dir.path().join("adapter.safetensors"), &model, &kind).unwrap();
    opt.save(&dir.path().join("optimizer.safetensors")).unwrap();

    let base = checkpoint::load_base(&dir.path().join("base.safetensors"), &d).unwrap();
    let (restored, kind_back) =
        checkpoint::load_adapter(&dir.path().join("adapter.safetensors"), base).unwrap();
    assert_eq!(kind_back, kind);
    assert_eq!(tensor_store::collect(&restored, |_| true), tensor_store::collect(&model, |_| true));
    let keys = tensor_store::load(&dir.path().join("adapter.safetensors")).unwrap().0;
    assert!(keys.contains_key("layers.1.gen.mlp.down_proj.lora.lora_a"));
    assert!(keys.contains_key("state_proj.lora.lora_b"));
    assert!(keys.contains_key("action_time_mlp_in.weight"));
    assert!(!keys.keys().any(|k| k.contains(".base.")), "adapter files hold no frozen weights");

    let opt_back =
        AdamW::load(&dir.path().join("optimizer.safetensors"), OptimConfig::default(), &d).unwrap();
    assert_eq!(opt_back.step, 2);
    assert_eq!(opt_back.state_tensors().0, opt.state_tensors().0);

    // A base file passed as an adapter is refused with the file named.
    let err = checkpoint::load_adapter(&dir.path().join("base.safetensors"), f.model(&AdapterKind::None, &d))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("base.safetensors") && err.contains("robofl-adapter-v1"), "{err}");
}

/// The InternVLA-A1-3B preset instantiates its adapter shapes without the frozen base.
#[test]
fn internvla_preset_instantiates_adapter_shapes() {
    let config = ModelConfig::preset("internvla-a1-3b").unwrap();
    let d = Device::flex();
    let lora = LoraConfig::default();
    let mut total = 0;
    let last_layer_or_state = |m: &&robofl_model::config::AdaptedModule| match m.path {
        ModulePath::Layer { layer, .. } => layer == 27,
        ModulePath::StateProj => true,
    };
    for m in config.adapted_modules().iter().filter(last_layer_or_state) {
        let adapter = robofl_adapters::Lora::new(&lora, m.d_in, m.d_out, 0, &d);
        assert_eq!(adapter.lora_a.val().dims(), [16, m.d_in]);
        assert_eq!(adapter.lora_b.val().dims(), [m.d_out, 16]);
        total += adapter.num_params();
    }
    assert_eq!(total, 622_592 + 2 * 360_448 + 16_896);
}

/// The analytic base count (used for the 3B preset's memory accounting) equals the
/// parameters a tiny model really allocates.
#[test]
fn analytic_base_params_match_the_allocated_model() {
    let f = fixture();
    let model = f.model(&AdapterKind::None, &Device::flex());
    assert_eq!(model.num_params(), f.config.base_params());
}

/// Pooling masks (paper, "Routed Expert Integration"): q^A averages the action
/// positions only, never the state token; q^U skips invalid U positions.
#[test]
fn pooled_routes_follow_the_path_masks() {
    use robofl_model::routing::{pool, summarize, PoolingMasks};
    let d = Device::flex();
    let f = fixture();
    let frames = f.frames();
    let refs: Vec<_> = frames.iter().collect();
    let batch = f.batcher.training(&refs[..2], &d);
    let masks = PoolingMasks::new(&batch.obs, f.config.chunk_size);
    let h = f.config.chunk_size;
    // A segment: state token with probability mass on expert 0, actions on expert 1.
    let mut probs = vec![0f32; 2 * (1 + h) * 2];
    for b in 0..2 {
        for t in 0..=h {
            let i = (b * (1 + h) + t) * 2;
            if t == 0 {
                probs[i] = 1.0
            } else {
                probs[i + 1] = 1.0
            }
        }
    }
    let probs = Tensor::<3>::from_data(burn::tensor::TensorData::new(probs, [2, 1 + h, 2]), &d);
    let (q, valid) = pool(probs, &masks.act);
    assert_eq!(values(q), vec![0.0, 1.0, 0.0, 1.0]);
    assert_eq!(valid, vec![true, true]);
    // A forward through a routed model yields one triplet per (layer, projection).
    let kind = AdapterKind::Experts {
        lora: LoraConfig::default(),
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
        router_context: 0,
    };
    let model = f.model(&kind, &d);
    let mut ctx = ForwardContext::eval();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let _ = model.loss(&batch, &mut rng, &mut ctx);
    let summary = summarize(&ctx.routes, &masks, 2, true);
    assert!(summarize(&ctx.routes, &masks, 2, false).triplets.is_empty());
    assert_eq!(summary.triplets.len(), f.config.num_layers * 7);
    let aux = values(summary.load_balance)[0];
    assert!(aux.is_finite() && aux > 0.0, "{aux}");
}

/// One table of adapted modules: the model's adapted linears are the config's modules,
/// in the same order, and every module's base weight, LoRA factors, expert bank and router
/// name a real parameter of the model.
#[test]
fn every_adapted_module_names_real_parameters() {
    let f = fixture();
    let d = Device::flex();
    let modules = f.config.adapted_modules();
    let lora = f.model(&AdapterKind::Lora(LoraConfig::default()), &d);
    let paths: Vec<ModulePath> = lora.adapted_linears().iter().map(|l| l.path).collect();
    assert_eq!(paths, modules.iter().map(|m| m.path).collect::<Vec<_>>());
    for (lin, m) in lora.adapted_linears().iter().zip(&modules) {
        assert_eq!((lin.d_in(), lin.d_out()), (m.d_in, m.d_out), "{}", m.path);
    }
    let lora_params = tensor_store::collect(&lora, |_| true);
    let kind = AdapterKind::Experts {
        lora: LoraConfig::default(),
        experts: 2,
        top_k: 1,
        gating: Gating::Dual,
        router_context: 0,
    };
    let experts_params = tensor_store::collect(&f.model(&kind, &d), |_| true);
    for m in &modules {
        for part in [Part::BaseWeight, Part::LoraA, Part::LoraB] {
            assert!(lora_params.contains_key(&m.path.key(part)), "{}", m.path.key(part));
        }
        for part in [Part::ExpertsA, Part::ExpertsB, Part::Router, Part::ExpertGate] {
            assert!(experts_params.contains_key(&m.path.key(part)), "{}", m.path.key(part));
        }
    }
    // Every adapter tensor of the model belongs to an adapted module.
    for key in experts_params.keys().filter(|k| k.contains(".experts.") || k.contains(".lora.")) {
        assert!(ModulePath::is_adapter_key(key), "{key}");
    }
}

/// `router_lr_scale` multiplies the routers' step alone, and `routers_only` steps leave
/// every other parameter and its moments untouched.
#[test]
fn router_learning_rate_scale_and_router_only_steps() {
    let f = fixture();
    let d = Device::flex().autodiff();
    let kind = AdapterKind::Experts {
        lora: LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 },
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
        router_context: 0,
    };
    let model = f.model(&kind, &d).with_scope(TrainScope::AdaptersAndHead);
    let frames: Vec<robofl_data::TrainingFrame> = (0..4).map(|t| f.spec.frame(&f.demos[0], t)).collect();
    let refs: Vec<&robofl_data::TrainingFrame> = frames.iter().collect();
    let batch = f.batcher.training(&refs, &d);
    let step = |config: OptimConfig, routers_only: bool| {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let loss = model.loss(&batch, &mut rng, &mut ForwardContext::eval()).total;
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let mut opt = AdamW::new(config);
        opt.routers_only = routers_only;
        let (next, _) = opt.step(model.clone(), grads);
        (tensor_store::collect(&next, |_| true), opt.state_tensors().0)
    };
    let before = tensor_store::collect(&model, |_| true);
    let config = OptimConfig { lr: 1e-3, warmup_steps: 0, max_grad_norm: None, ..Default::default() };
    let (plain, _) = step(config.clone(), false);
    let (scaled, _) = step(OptimConfig { router_lr_scale: 3.0, ..config.clone() }, false);
    let (routers, moments) = step(config, true);
    let moved = |after: &tensor_store::TensorMap, key: &str| -> Vec<f64> {
        let (a, b) = (&after[key].data, &before[key].data);
        a.iter().zip(b).map(|(x, y)| (*x - *y) as f64).collect()
    };
    let router = "layers.1.act.mlp.up_proj.experts.router.weight";
    let expert = "layers.1.act.mlp.up_proj.experts.lora_a";
    let (one, three) = (moved(&plain, router), moved(&scaled, router));
    assert!(one.iter().any(|v| v.abs() > 1e-6), "the router moves");
    for (a, b) in one.iter().zip(&three) {
        assert!((b - 3.0 * a).abs() <= 1e-6 + 1e-3 * b.abs(), "router step {b} is not 3 x {a}");
    }
    assert_eq!(moved(&plain, expert), moved(&scaled, expert), "experts keep their rate");
    assert!(moved(&routers, router).iter().any(|v| v.abs() > 1e-6));
    for (key, value) in &routers {
        if !key.contains("router") {
            assert_eq!(value, &before[key], "{key} changed in a router-only step");
        }
    }
    assert!(moments.keys().all(|k| k.contains("router")), "moments only for routers");
}
