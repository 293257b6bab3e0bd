//! Raw camera frames, a task text and a state into one observation the model runs on.

use std::path::{Path, PathBuf};

use burn::tensor::{Distribution, Tensor};
use robofl_adapters::{AdapterKind, ForwardContext};
use robofl_model::internvla::observation::{observe, ObservationError};
use robofl_model::internvla::prompt::PromptTokenizer;
use robofl_model::internvla::{checkpoint, InternVlaA1};
use robofl_model::ModelConfig;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

#[test]
fn frames_text_and_state_make_an_observation_the_model_samples_from() {
    let device = robofl_model::default_device();
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    let model = InternVlaA1::new(&config, &AdapterKind::None, 0, &device).unwrap();
    let model = checkpoint::load(model, &fixture().join("checkpoint")).unwrap();
    // The fixture's vocabulary has 512 ids; the toy tokenizer's 368 fit in it.
    let tokenizer = PromptTokenizer::from_file(&fixture().join("tokenizer.json"), 8).unwrap();
    let frames = |t: usize| Tensor::<4>::random([t, 3, 40, 56], Distribution::Uniform(0.0, 1.0), &device);
    let views = vec![Some(frames(2)), None, Some(frames(2))];
    let state = Tensor::<1>::zeros([8], &device);
    let observed =
        observe(&model, &tokenizer, &views, "pick up the red block", state.clone(), &device).unwrap();
    let obs = &observed.observation;
    // 32 × 32 after resize with pad, 8 × 8 patches of 4 pixels, 16 merged tokens per view.
    assert_eq!(obs.image_grids, vec![[1, 8, 8]; 3]);
    assert_eq!(obs.pixel_values.dims(), [3 * 64, 96]);
    let rows = |a: usize| obs.pixel_values.clone().narrow(0, a, 64).into_data();
    assert_eq!(rows(64), rows(0), "a missing view reuses the previous view's pixels");
    assert_eq!(obs.lang_tokens[0].len(), 3 * 18 + 8);
    assert_eq!(obs.view_masks, vec![vec![true, false, true]]);
    assert!(obs.lang_masks[0][18..36].iter().all(|m| !m));
    assert_eq!(obs.gen_latents.dims(), [1, 3, 2, 16, 32, 32]);
    assert_eq!(observed.frames.dims(), [1, 3, 2, 3, 32, 32]);
    let noise = Tensor::<3>::random([1, 4, 8], Distribution::Normal(0.0, 1.0), &device);
    let sampled = model.sample_actions(obs, noise, 10, &mut ForwardContext::eval()).unwrap();
    let actions = sampled.actions.into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
    assert_eq!(actions.len(), 32);
    assert!(actions.iter().all(|a| a.is_finite()));

    // Training needs the future frame: three frames per view.
    let views = vec![Some(frames(3)), Some(frames(3)), None];
    let observed = observe(&model, &tokenizer, &views, "stack 3 cubes", state.clone(), &device).unwrap();
    let chunk = Tensor::<3>::zeros([1, 4, 8], &device);
    let pass = model
        .training_pass(&observed.observation, chunk.clone(), chunk, &[0.5], &mut ForwardContext::eval())
        .unwrap();
    assert!(model.loss(&pass, 8).into_scalar::<f32>().is_finite());

    for (views, fault) in [
        (vec![None, Some(frames(2))], "view 0"),
        (vec![Some(frames(2)), Some(frames(3))], "view 1"),
        (vec![Some(frames(1))], "view 0"),
    ] {
        let err = observe(&model, &tokenizer, &views, "x", state.clone(), &device).map(|_| ()).unwrap_err();
        assert!(matches!(err, ObservationError::View { .. }) && err.to_string().starts_with(fault), "{err}");
    }
}
