//! An upstream InternVLA-A1 checkpoint served: camera images of any size, a prompt and a
//! state in, a chunk of robot actions out (the committed small random checkpoint).

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use robofl_model::internvla::checkpoint::BaseStorage;
use robofl_model::ModelConfig;
use robofl_serve::msgpack_numpy::{map, NdArray};
use robofl_serve::ServedPolicy;
use robofl_serve::ViewHistory;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

fn image(h: usize, w: usize, seed: u8) -> Value {
    let data: Vec<u8> = (0..h * w * 3).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)).collect();
    NdArray::u8_value(&[h, w, 3], data)
}

fn policy() -> ServedPolicy {
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    let device = robofl_model::default_device();
    ServedPolicy::load_internvla(
        &fixture().join("checkpoint"),
        &config,
        &fixture().join("tokenizer.json"),
        None,
        BaseStorage::F32,
        &device,
    )
    .unwrap()
}

#[test]
fn images_prompt_and_state_give_a_chunk_of_actions() {
    let policy = policy();
    assert_eq!(
        policy.io.image_keys,
        vec![
            Some("observation/images/image0".to_string()),
            Some("observation/images/image1".to_string()),
            Some("observation/images/image2".to_string())
        ]
    );
    let request = |seed: u8| {
        map(vec![
            ("observation/images/image0", image(48, 64, seed)),
            ("observation/images/image1", image(30, 30, seed + 1)),
            ("observation/images/image2", image(48, 64, seed + 2)),
            ("observation/state", NdArray::f32_value(&[8], &[0.1; 8])),
            ("prompt", Value::String("pick up the red block".into())),
        ])
    };
    let mut history = ViewHistory::new();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (shape, actions) = policy.infer(&request(1), &mut history, &mut rng).unwrap();
    assert_eq!(shape, vec![4, 8]);
    assert!(actions.iter().all(|a| a.is_finite()));
    // The same request from the same noise seed gives the same chunk; another image another.
    let again =
        policy.infer(&request(1), &mut ViewHistory::new(), &mut ChaCha8Rng::seed_from_u64(0)).unwrap().1;
    assert_eq!(again, actions);
    let other =
        policy.infer(&request(9), &mut ViewHistory::new(), &mut ChaCha8Rng::seed_from_u64(0)).unwrap().1;
    assert_ne!(other, actions);
    assert_eq!(history.len(), 3, "the current images are the next request's past frames");
}

#[test]
fn bad_requests_are_answered_with_the_reason() {
    let policy = policy();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let base = |image0: Value, state: Value| {
        map(vec![
            ("observation/images/image0", image0),
            ("observation/images/image1", image(8, 8, 0)),
            ("observation/images/image2", image(8, 8, 0)),
            ("observation/state", state),
            ("prompt", Value::String("x".into())),
        ])
    };
    let state = || NdArray::f32_value(&[8], &[0.0; 8]);
    for (request, reason) in [
        (base(image(0, 8, 0), state()), "observation/images/image0"),
        (base(image(5000, 2, 0), state()), "observation/images/image0"),
        (base(NdArray::f32_value(&[8, 8, 3], &[0.0; 192]), state()), "uint8"),
        (base(image(8, 8, 0), NdArray::f32_value(&[7], &[0.0; 7])), "observation/state"),
        (base(image(8, 8, 0), NdArray::f32_value(&[8], &[f32::NAN; 8])), "non-finite"),
    ] {
        let err = policy.infer(&request, &mut ViewHistory::new(), &mut rng).unwrap_err();
        assert!(err.0.contains(reason), "{reason}: {}", err.0);
    }
}

#[test]
fn a_checkpoint_that_does_not_fit_is_refused_before_serving() {
    let device = robofl_model::default_device();
    let big = ModelConfig::preset("internvla-a1-3b").unwrap();
    let err = ServedPolicy::load_internvla(
        &fixture().join("checkpoint"),
        &big,
        &fixture().join("tokenizer.json"),
        None,
        BaseStorage::F32,
        &device,
    )
    .err()
    .expect("refused");
    assert!(err.to_string().contains("does not fit the model"), "{err}");
    let tiny = ModelConfig::preset("tiny").unwrap();
    let err = ServedPolicy::load_internvla(
        &fixture().join("checkpoint"),
        &tiny,
        &fixture().join("tokenizer.json"),
        None,
        BaseStorage::F32,
        &device,
    )
    .err()
    .expect("refused");
    assert!(err.to_string().contains("[backbone]"), "{err}");
}
