//! Parity with upstream InternVLA-A1 (PyTorch), on the small random configuration that
//! `tests/reference/internvla/make_fixture.py` built from upstream's own code.

use std::path::{Path, PathBuf};

use robofl_adapters::AdapterKind;
use robofl_model::internvla::parity::{self, Output};
use robofl_model::internvla::{checkpoint, InternVlaA1};
use robofl_model::ModelConfig;

/// Per tensor: `max |ours − upstream| ≤ TOLERANCE · max |upstream|` (f32 both sides).
const TOLERANCE: f32 = 1e-4;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

fn model() -> InternVlaA1 {
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    let device = robofl_model::default_device();
    InternVlaA1::new(&config, &AdapterKind::None, 0, &device).unwrap()
}

#[test]
fn every_intermediate_matches_upstream() {
    let device = robofl_model::default_device();
    let model = checkpoint::load(model(), &fixture().join("checkpoint")).unwrap();
    let ours = parity::run(&model, &fixture().join("inputs.safetensors"), &device).unwrap();
    let upstream = parity::read_outputs(&fixture().join("expected.safetensors")).unwrap();
    assert!(upstream.len() > 20, "the fixture holds {} outputs", upstream.len());
    let mut report = Vec::new();
    for (name, expected) in &upstream {
        let got = ours.get(name).unwrap_or_else(|| panic!("robofl computes no '{name}'"));
        assert_eq!(got.shape(), expected.shape(), "{name}: shape");
        match (got, expected) {
            (Output::Float { values: a, .. }, Output::Float { values: b, .. }) => {
                let err = parity::relative_error(a, b);
                report.push(format!("{name}: {err:.2e}"));
                assert!(
                    err <= TOLERANCE,
                    "{name}: relative error {err:.3e} > {TOLERANCE:e}\n{}",
                    report.join("\n")
                );
            }
            (Output::Int { values: a, .. }, Output::Int { values: b, .. }) => assert_eq!(a, b, "{name}"),
            _ => panic!("{name}: dtype differs"),
        }
    }
    // Upstream ran ten Euler steps; so must we.
    assert_eq!(ours.keys().filter(|k| k.starts_with("sample.velocity.")).count(), 10);
    println!("{}", report.join("\n"));
}

#[test]
fn observations_that_do_not_fit_are_refused_by_input_name() {
    let device = robofl_model::default_device();
    let model = model();
    let file = fixture().join("inputs.safetensors");
    let refused = |mutate: &dyn Fn(&mut parity::ParityInputs), name: &str| {
        let mut inputs = parity::read_inputs(&file, &device).unwrap();
        mutate(&mut inputs);
        let mut ctx = robofl_adapters::ForwardContext::eval();
        let parity::ParityInputs { observation, actions, noise, time, sample_noise, .. } = inputs;
        let train =
            model.training_pass(&observation, actions, noise, &time, &mut ctx).map(|_| ()).unwrap_err();
        assert!(train.to_string().starts_with(name), "{name}: {train}");
        let sample = model.sample_actions(&observation, sample_noise, 10, &mut ctx).map(|_| ());
        if name != "actions" && name != "noise" && name != "time" {
            assert!(sample.unwrap_err().to_string().starts_with(name), "{name}");
        }
    };
    refused(&|i| i.observation.lang_tokens[0][20] = 512, "lang_tokens");
    refused(&|i| i.observation.lang_tokens[1][1] = 7, "lang_tokens");
    refused(&|i| i.observation.lang_masks[1].pop().map_or((), |_| ()), "lang_masks");
    refused(&|i| i.observation.view_masks[0].push(true), "img_masks");
    refused(&|i| i.observation.image_grids[0] = [1, 3, 4], "image_grid_thw");
    refused(&|i| i.observation.image_grids.pop().map_or((), |_| ()), "image_grid_thw");
    refused(
        &|i| i.observation.pixel_values = i.observation.pixel_values.clone().narrow(0, 0, 10),
        "pixel_values",
    );
    refused(&|i| i.observation.state = i.observation.state.clone().narrow(1, 0, 7), "state");
    refused(
        &|i| i.observation.gen_latents = i.observation.gen_latents.clone().narrow(4, 0, 7),
        "gen_latents",
    );
    refused(&|i| i.actions = i.actions.clone().narrow(1, 0, 3), "actions");
    refused(&|i| i.time = vec![0.5], "time");
    refused(&|i| i.time[0] = f32::NAN, "time");
}

#[test]
fn the_loss_is_upstreams_and_a_lora_step_trains_only_adapters_and_head() {
    use burn::optim::GradientsParams;
    use robofl_adapters::{tensor_store, LoraConfig};
    use robofl_model::optim::{AdamW, OptimConfig};
    let device = robofl_model::default_device().autodiff();
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    let kind = AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 });
    let model = InternVlaA1::new(&config, &kind, 3, &device).unwrap();
    let model = checkpoint::load(model, &fixture().join("checkpoint")).unwrap();
    let model = model.with_scope(robofl_model::TrainScope::AdaptersAndHead);
    let inputs = parity::read_inputs(&fixture().join("inputs.safetensors"), &device).unwrap();
    let mut ctx = robofl_adapters::ForwardContext::eval();
    let parity::ParityInputs { observation, actions, noise, time, .. } = inputs;
    let pass = model.training_pass(&observation, actions, noise, &time, &mut ctx).unwrap();
    // Upstream: mean of (v − u)² over the first 5 action dims, plus 0.01 · loss_gen.
    let upstream = parity::read_outputs(&fixture().join("expected.safetensors")).unwrap();
    let (Output::Float { values: elementwise, .. }, Output::Float { values: gen, .. }) =
        (&upstream["train.loss_action"], &upstream["train.loss_gen"])
    else {
        panic!("float outputs")
    };
    let kept: Vec<f32> = elementwise.chunks(8).flat_map(|row| row[..5].to_vec()).collect();
    let expected = kept.iter().sum::<f32>() / kept.len() as f32 + 0.01 * gen[0];
    let loss = model.loss(&pass, 5);
    let got = loss.clone().into_scalar::<f32>();
    assert!((got - expected).abs() <= 1e-4 * expected.abs(), "{got} vs {expected}");

    let before = tensor_store::collect(&model, |_| true);
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let (model, report) = AdamW::new(OptimConfig::default()).step(model, grads);
    assert!(report.grad_norm.is_finite() && report.grad_norm > 0.0);
    let after = tensor_store::collect(&model, |_| true);
    let changed: Vec<&String> = after.keys().filter(|k| after[*k] != before[*k]).collect();
    assert!(changed.iter().any(|k| k.ends_with("lora.lora_b")), "LoRA B trains");
    assert!(changed.iter().any(|k| k.starts_with("action_out_proj")), "the action head trains");
    for k in &changed {
        assert!(robofl_model::TrainScope::AdaptersAndHead.trains(k), "{k} changed but is frozen");
    }
}
