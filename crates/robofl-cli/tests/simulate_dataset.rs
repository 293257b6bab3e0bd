//! `robofl simulate` on a LeRobot dataset: task silos by the dataset's task strings, the
//! base pretrained on the dataset, every method evaluated by held-out action error, and
//! deployments that `robofl serve` can load (they carry the dataset's I/O contract).

use std::path::Path;
mod common;
use common::robofl;

const MANIFEST: &str = r#"
name = "fixture"
benchmark = "lerobot fixture"
task_count = 2

[[clients]]
name = "pusher"
tasks = ["push the red block to the left"]

[[clients]]
name = "presser"
tasks = ["press the green button"]

# Two tasks, two clients: the server has no residual group and no refinement steps.
[server]
tasks = []
"#;

#[test]
fn simulate_trains_every_method_on_a_lerobot_dataset() {
    simulate_on("lerobot/v21");
}

/// The same on the video fixture (AV1 cameras, lerobot 0.3.3's default codec).
#[test]
fn simulate_trains_every_method_on_a_lerobot_video_dataset() {
    simulate_on("lerobot_video/v21_av1");
}

/// H.264 cameras go through the ffmpeg program: without it, the run fails at load with
/// one line naming the file, the feature and what to install; with it (CI installs it;
/// docs/video.md), it trains.
#[test]
fn pretrain_reads_an_h264_video_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_video/v30_h264");
    let pretrain = |out: &str| {
        let mut cmd = robofl();
        cmd.arg("pretrain").arg("--out").arg(dir.path().join(out)).arg("--dataset").arg(&dataset).args([
            "--steps",
            "1",
            "--batch-size",
            "2",
            "--warmup",
            "0",
        ]);
        cmd
    };
    let o = pretrain("without").env("ROBOFL_FFMPEG", "/nonexistent/ffmpeg").output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr.contains("file-000.mp4")
            && stderr.contains("observation.images")
            && stderr.contains("install"),
        "{stderr}"
    );
    assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
    assert!(!dir.path().join("without").exists(), "nothing written");

    let have_ffmpeg =
        std::process::Command::new("ffmpeg").arg("-version").output().is_ok_and(|o| o.status.success());
    assert!(have_ffmpeg || std::env::var_os("ROBOFL_REQUIRE_FFMPEG").is_none(), "CI must have ffmpeg");
    if have_ffmpeg {
        let o = pretrain("with").output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(dir.path().join("with/policy_io.json").exists());
    } else {
        eprintln!("NOTE: H.264 training check skipped: the ffmpeg program is not on PATH");
    }
}

/// A dataset whose video cannot be decoded fails the run at load, in one line naming the
/// file, and leaves no run directory behind.
#[test]
fn a_damaged_video_dataset_leaves_no_run_directory() {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            if e.path().is_dir() {
                copy(&e.path(), &to.join(e.file_name()));
            } else {
                std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
            }
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("v21_av1");
    copy(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_video/v21_av1"), &dataset);
    let video = dataset.join("videos/chunk-000/observation.images.top/episode_000002.mp4");
    let bytes = std::fs::read(&video).unwrap();
    std::fs::write(&video, &bytes[..bytes.len() / 2]).unwrap();
    let (config, manifest) = smoke_run_files(dir.path(), r#"["fedavg"]"#);
    let out = dir.path().join("run");
    let o = simulate(&config, &out, &dataset, &manifest);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("episode_000002.mp4"), "{stderr}");
    assert!(stderr.contains("observation.images.top"), "{stderr}");
    assert!(!out.exists(), "the run directory was written: {stderr}");
}

/// The fixture manifest and the embedded default config cut to a smoke run of `methods`
/// (a TOML list), written into `dir`: (config, manifest).
fn smoke_run_files(dir: &Path, methods: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let manifest = dir.join("fixture.toml");
    std::fs::write(&manifest, MANIFEST).unwrap();
    let config = dir.join("sim.toml");
    let text = include_str!("../../../configs/simulate/builtin.toml")
        .replace(
            r#"methods = ["centralized", "fedavg", "fedmoe", "mosaic", "mosaic-fard", "mosaic-fard-pcea"]"#,
            &format!("methods = {methods}"),
        )
        .replace("rounds = 4", "rounds = 1")
        .replace("local_steps = 40", "local_steps = 2")
        .replace("server_steps = 40", "server_steps = 0")
        .replace("min_participants = 4", "min_participants = 2")
        .replace("pretrain_steps = 2000", "pretrain_steps = 2")
        .replace("client_batch_size = 16", "client_batch_size = 2")
        .replace("server_batch_size = 16", "server_batch_size = 2");
    std::fs::write(&config, text).unwrap();
    (config, manifest)
}

fn simulate(config: &Path, out: &Path, dataset: &Path, manifest: &Path) -> std::process::Output {
    robofl()
        .arg("simulate")
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(out)
        .arg("--dataset")
        .arg(dataset)
        .arg("--manifest")
        .arg(manifest)
        .output()
        .unwrap()
}

fn simulate_on(fixture: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (config, manifest) = smoke_run_files(dir.path(), r#"["centralized", "fedavg", "mosaic"]"#);
    let dataset = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures").join(fixture);
    let out = dir.path().join("run");
    let o = simulate(&config, &out, &dataset, &manifest);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("held-out action error"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let methods = report["methods"].as_array().unwrap();
    assert_eq!(methods.len(), 3);
    // PCEA's evidence comes from server refinement, which this manifest has none of.
    let refused = robofl()
        .arg("simulate")
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(dir.path().join("refused"))
        .args(["--methods", "mosaic-fard-pcea"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("server_steps > 0"), "{err}");
    for m in std::iter::once(&report["base"]).chain(methods) {
        assert_eq!(m["metric"], "held_out_action_mse");
        let tasks: Vec<&str> =
            m["per_task"].as_array().unwrap().iter().map(|t| t["task"].as_str().unwrap()).collect();
        assert_eq!(tasks, ["push the red block to the left", "press the green button"]);
        assert!(m["overall"].as_f64().unwrap().is_finite() && m["overall"].as_f64().unwrap() > 0.0);
        let owners: Vec<&String> = m["per_family"].as_object().unwrap().keys().collect();
        assert_eq!(owners, ["client 0 (pusher)", "client 1 (presser)"]);
    }
    for file in ["base/policy_io.json", "mosaic/deployment/policy_io.json"] {
        let io: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(file)).unwrap()).unwrap();
        assert_eq!(io["state_dim"], 4, "{file}");
    }
    assert!(out.join("mosaic/deployment/client_0.safetensors").exists());
}
