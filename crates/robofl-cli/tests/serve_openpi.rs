//! `robofl pretrain` and `robofl train` on the LeRobot fixtures (images in parquet, and AV1
//! video), then `robofl serve` driven
//! by the unmodified `openpi-client` from PyPI (a throwaway venv the test script makes):
//! metadata frame first, action chunks of the announced shape, the same actions on a new
//! connection under the same seed, openpi's error convention, `/healthz`; and an upstream
//! InternVLA-A1 checkpoint (the small random fixture) served the same way.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

mod common;
use common::{robofl, Killed};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn run(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{cmd:?} failed: {text}");
    text
}

/// Starts `robofl serve ARGS --port 0`, drives it with openpi-client, returns its report.
fn serve_and_drive(args: &[&std::ffi::OsStr], prompt: &str) -> serde_json::Value {
    let mut child = robofl()
        .arg("serve")
        .args(args)
        .args(["--port", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    // Keep reading: a closed pipe would kill the server at its next line.
    std::thread::spawn(move || lines.for_each(drop));
    let _server = Killed(child);
    let port = first.rsplit(':').next().unwrap().trim().to_string();
    assert!(first.starts_with("listening on ws://127.0.0.1:"), "{first}");

    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("openpi-client-venv");
    {
        // Both tests share one venv; the first makes it while the other waits.
        static SETUP: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _one_at_a_time = SETUP.lock().unwrap_or_else(|e| e.into_inner());
        run(Command::new("bash").arg(repo().join("tests/openpi/setup_venv.sh")).arg(&venv));
    }
    let out = run(Command::new(venv.join("bin/python"))
        .arg(repo().join("tests/openpi/drive.py"))
        .args([&port, prompt]));
    serde_json::from_str(out.lines().last().unwrap()).unwrap()
}

#[test]
fn openpi_client_drives_a_policy_trained_on_a_lerobot_dataset() {
    pretrain_train_serve(&repo().join("tests/fixtures/lerobot/v30"), &["observation/images/top"]);
}

/// The same on a dataset whose two cameras are AV1 video (lerobot's default): one per
/// view slot of the model.
#[test]
fn openpi_client_drives_a_policy_trained_on_a_lerobot_video_dataset() {
    pretrain_train_serve(
        &repo().join("tests/fixtures/lerobot_video/v30_av1"),
        &["observation/images/top", "observation/images/wrist"],
    );
}

fn pretrain_train_serve(dataset: &Path, image_keys: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let (base, lora) = (dir.path().join("base"), dir.path().join("lora"));
    let steps = ["--steps", "2", "--batch-size", "2", "--warmup", "1"];
    run(robofl().arg("pretrain").arg("--out").arg(&base).arg("--dataset").arg(dataset).args(steps));
    assert!(base.join("policy_io.json").exists());
    let task = "press the green button";
    run(robofl()
        .args(["train", "--adapter", "lora", "--rank", "4"])
        .arg("--base")
        .arg(&base)
        .arg("--out")
        .arg(&lora)
        .arg("--dataset")
        .arg(dataset)
        .args(["--tasks", task, "--actions", "delta"])
        .args(steps));
    let io: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(lora.join("policy_io.json")).unwrap()).unwrap();
    assert_eq!(io["action_mode"], "delta");

    let report = serve_and_drive(
        &[
            "--base".as_ref(),
            base.as_os_str(),
            "--adapter".as_ref(),
            lora.as_os_str(),
            "--seed".as_ref(),
            "7".as_ref(),
        ],
        task,
    );

    let meta = &report["metadata"];
    assert_eq!(meta["server"], "robofl");
    assert_eq!(meta["image_keys"], serde_json::json!(image_keys));
    assert_eq!(meta["image_shape"], serde_json::json!([32, 32, 3]), "the tiny model's view size");
    assert_eq!(
        (meta["state_key"].as_str(), meta["state_dim"].as_u64()),
        (Some("observation/state"), Some(4))
    );
    assert_eq!((meta["action_horizon"].as_u64(), meta["action_dim"].as_u64()), (Some(8), Some(3)));
    assert_eq!(report["shapes"], serde_json::json!([[8, 3], [8, 3], [8, 3]]));
    assert_eq!(report["dtypes"], serde_json::json!(["float32", "float32", "float32"]));
    assert_eq!(report["first"], report["second"], "same seed, same requests: same actions");
    assert_ne!(report["first"][0], report["first"][1], "each request draws fresh noise");
    assert!(report["timing_keys"].as_array().unwrap().iter().any(|k| k == "infer_ms"));
    let error = report["error"].as_str().expect("a bad observation raises in the client");
    assert!(error.contains("observation/state") && error.contains("missing"), "{error}");
    assert_eq!(report["health"], "OK\n");
}

#[test]
fn openpi_client_drives_an_upstream_internvla_checkpoint() {
    let f = repo().join("tests/reference/internvla");
    let (checkpoint, model, tokenizer) =
        (f.join("checkpoint"), f.join("tiny.toml"), f.join("tokenizer.json"));
    let report = serve_and_drive(
        &[
            "--base".as_ref(),
            checkpoint.as_os_str(),
            "--model".as_ref(),
            model.as_os_str(),
            "--tokenizer".as_ref(),
            tokenizer.as_os_str(),
        ],
        "pick up the red block",
    );
    let meta = &report["metadata"];
    assert_eq!(meta["model"], "internvla-a1-parity-tiny");
    assert_eq!(
        meta["image_keys"],
        serde_json::json!([
            "observation/images/image0",
            "observation/images/image1",
            "observation/images/image2"
        ])
    );
    assert_eq!((meta["action_horizon"].as_u64(), meta["action_dim"].as_u64()), (Some(4), Some(8)));
    assert_eq!(report["shapes"], serde_json::json!([[4, 8], [4, 8], [4, 8]]));
    assert_eq!(report["first"], report["second"], "same seed, same requests: same actions");
    assert_eq!(report["health"], "OK\n");
}
