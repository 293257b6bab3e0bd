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

fn relative_error(ours: &[f32], upstream: &[f32]) -> f32 {
    let scale = upstream.iter().fold(0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
    let diff = ours.iter().zip(upstream).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    diff / scale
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
                let err = relative_error(a, b);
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
