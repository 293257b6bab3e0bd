//! Upstream's image preprocessing (LeRobot's resize with pad, then transformers' Qwen2-VL
//! fast image processor), against `tests/reference/internvla/make_processor_fixture.py`.

use std::path::Path;

use burn::tensor::Tensor;
use robofl_model::internvla::parity::{self, Output};
use robofl_model::internvla::processor::{process, smart_resize, ProcessorConfig};
use robofl_model::internvla::VisionConfig;

fn vision() -> VisionConfig {
    VisionConfig {
        depth: 1,
        hidden: 32,
        mlp: 64,
        num_heads: 2,
        patch_size: 4,
        temporal_patch_size: 2,
        spatial_merge_size: 2,
        num_position_embeddings: 16,
        deepstack_layers: vec![],
    }
}

fn floats(o: &Output) -> (&[usize], &[f32]) {
    match o {
        Output::Float { shape, values } => (shape, values),
        Output::Int { .. } => panic!("float expected"),
    }
}

#[test]
fn smart_resize_is_qwens() {
    // Expected values printed by transformers' `smart_resize` (make_processor_fixture.out).
    // Qwen3-VL-2B at upstream's 224 × 224: up to 256 × 256 (the area floor is 256²).
    assert_eq!(smart_resize(224, 224, 32, 65_536, 16_777_216), (256, 256));
    assert_eq!(smart_resize(480, 640, 32, 65_536, 16_777_216), (480, 640));
    assert_eq!(smart_resize(1000, 100, 28, 3136, 100_000), (980, 84));
    assert_eq!(smart_resize(32, 32, 8, 64, 256), (16, 16));
}

#[test]
fn frames_become_upstreams_pixel_patches() {
    let file =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla/processor.safetensors");
    let reference = parity::read_outputs(&file).unwrap_or_else(|e| panic!("{e}"));
    let device = robofl_model::default_device();
    let cases = [(32, 48 * 48, 4096 * 4096), (32, 8 * 8, 16 * 16)];
    for (k, (image_size, min_pixels, max_pixels)) in cases.into_iter().enumerate() {
        let config = ProcessorConfig { image_size, min_pixels, max_pixels, ..ProcessorConfig::default() };
        let (shape, values) = floats(&reference[&format!("case{k}.cameras")]);
        let cameras =
            Tensor::<4>::from_data(burn::tensor::TensorData::new(values.to_vec(), shape.to_vec()), &device);
        let (_, want_padded) = floats(&reference[&format!("case{k}.padded")]);
        let (_, want_patches) = floats(&reference[&format!("case{k}.pixel_values")]);
        let Output::Int { values: want_grids, .. } = &reference[&format!("case{k}.image_grid_thw")] else {
            panic!("grids")
        };
        let mut padded = Vec::new();
        let mut patches = Vec::new();
        let mut grids = Vec::new();
        for view in 0..shape[0] {
            let frame = cameras.clone().narrow(0, view, 1).reshape([3, shape[2], shape[3]]);
            let out = process(frame, &vision(), &config).unwrap();
            padded.extend(out.padded.into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
            patches.extend(out.patches.into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
            grids.extend(out.grid.iter().map(|&g| g as i64));
        }
        assert_eq!(&grids, want_grids, "case {k}: grids");
        let padded_err = parity::relative_error(&padded, want_padded);
        assert!(padded_err <= 1e-5, "case {k}: resize with pad, {padded_err:e}");
        assert_eq!(patches.len(), want_patches.len(), "case {k}: patch count");
        let err = parity::relative_error(&patches, want_patches);
        assert!(err <= 1e-4, "case {k}: pixel patches, relative error {err:e}");
    }
}

#[test]
fn a_frame_that_is_not_rgb_is_refused() {
    let device = robofl_model::default_device();
    let gray = Tensor::<3>::zeros([1, 8, 8], &device);
    let err = process(gray, &vision(), &ProcessorConfig::default()).map(|_| ()).unwrap_err();
    assert!(err.contains("(3, H, W)"), "{err}");
}
