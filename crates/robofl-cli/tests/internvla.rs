//! The InternVLA-A1 commands on the committed upstream fixture: `robofl parity` writes
//! every intermediate, agrees with upstream's and names the tensor at fault when it does
//! not; `robofl import/export --peft` round-trip peft's own adapter.

use std::path::{Path, PathBuf};

mod common;
use common::robofl;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

fn parity(out: &Path, extra: &[&str]) -> std::process::Output {
    let f = fixture();
    let mut args: Vec<String> = [
        "parity",
        "--base",
        f.join("checkpoint").to_str().unwrap(),
        "--model",
        f.join("tiny.toml").to_str().unwrap(),
        "--inputs",
        f.join("inputs.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    robofl().args(&args).output().unwrap()
}

#[test]
fn parity_writes_intermediates_that_match_upstream() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ours.safetensors");
    let expected = fixture().join("expected.safetensors");
    let o = parity(&out, &["--expected", expected.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("all 24 intermediates within 1e-4 of upstream"), "{stdout}");
    let written = robofl_model::internvla::parity::read_outputs(&out).unwrap();
    for name in
        ["vision.features", "train.layers.1.gen", "train.position_ids", "sample.actions", "sample.velocity.9"]
    {
        assert!(written.contains_key(name), "{name} not written");
    }
}

#[test]
fn a_differing_intermediate_fails_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ours.safetensors");
    assert!(parity(&out, &[]).status.success());
    // Our own output, one value moved, stands in for an upstream that disagrees.
    let mut outputs = robofl_model::internvla::parity::read_outputs(&out).unwrap();
    if let Some(robofl_model::internvla::parity::Output::Float { values, .. }) =
        outputs.get_mut("train.velocity")
    {
        values[3] += 1.0;
    }
    let tampered = dir.path().join("tampered.safetensors");
    std::fs::write(&tampered, robofl_model::internvla::parity::to_bytes(&outputs).unwrap()).unwrap();
    let o = parity(&out, &["--expected", tampered.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("1 of") && stderr.contains("train.velocity"), "{stderr}");
}

#[test]
fn an_unreadable_inputs_file_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ours.safetensors");
    let f = fixture();
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"not safetensors").unwrap();
    let o = robofl()
        .args(["parity", "--base", f.join("checkpoint").to_str().unwrap(), "--model"])
        .arg(f.join("tiny.toml"))
        .arg("--inputs")
        .arg(&bad)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("bad.safetensors") && stderr.contains("not a safetensors file"), "{stderr}");
    assert!(!out.exists(), "nothing is written for refused inputs");
}

#[test]
fn peft_import_then_export_gives_back_the_same_tensors() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let adapter = dir.path().join("adapter.safetensors");
    let exported = dir.path().join("exported");
    let o = robofl()
        .args(["import", "--peft"])
        .arg(f.join("peft_adapter"))
        .arg("--model")
        .arg(f.join("tiny.toml"))
        .arg("--out")
        .arg(&adapter)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o =
        robofl().args(["export", "--peft"]).arg(&exported).arg("--adapter").arg(&adapter).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let load = |p: PathBuf| robofl_adapters::tensor_store::load(&p).unwrap().0;
    assert_eq!(
        load(exported.join("adapter_model.safetensors")),
        load(f.join("peft_adapter/adapter_model.safetensors"))
    );
    // The exported adapter on our model gives upstream's outputs with peft's adapter.
    let out = dir.path().join("ours.safetensors");
    let expected = f.join("expected_peft.safetensors");
    let o = parity(&out, &["--peft", exported.to_str().unwrap(), "--expected", expected.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn peft_commands_refuse_what_has_no_upstream_counterpart() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    // The stand-in model is not InternVLA-A1.
    let o = robofl()
        .args(["import", "--peft"])
        .arg(f.join("peft_adapter"))
        .args(["--model", "tiny", "--out"])
        .arg(dir.path().join("a.safetensors"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("no [backbone] section"), "{stderr}");
    // Exporting needs a source.
    let o = robofl().args(["export", "--peft"]).arg(dir.path().join("x")).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    // A directory that is no PEFT adapter is named.
    let o = robofl()
        .args(["import", "--peft"])
        .arg(dir.path())
        .arg("--model")
        .arg(f.join("tiny.toml"))
        .arg("--out")
        .arg(dir.path().join("a.safetensors"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("adapter_config.json"), "{stderr}");
    assert!(!dir.path().join("a.safetensors").exists());
}

#[test]
fn base_storage_is_chosen_by_flag_and_an_unknown_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ours.safetensors");
    let expected = fixture().join("expected.safetensors");
    let o = parity(&out, &["--base-storage", "bf16", "--expected", expected.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = parity(&dir.path().join("other.safetensors"), &["--base-storage", "f16"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("--base-storage") && stderr.contains("choose f32 or bf16"), "{stderr}");
}
