//! `robofl dataset info` and `robofl dataset frames` on the lerobot-written fixtures, and
//! every bad flag refused with one line and nothing written.

use std::path::{Path, PathBuf};

use safetensors::SafeTensors;

mod common;
use common::robofl;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures")
}

fn run(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let o = robofl().args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into(), String::from_utf8_lossy(&o.stderr).into())
}

#[test]
fn info_names_version_features_codecs_episodes_and_tasks() {
    let video = fixtures().join("lerobot_video/v30_av1");
    let (ok, text, err) = run(&["dataset".as_ref(), "info".as_ref(), video.as_os_str()]);
    assert!(ok, "{err}");
    for needle in
        ["v3.0", "observation.images.top", "av1 yuv420p", "av01.", "27 frames of 64×96", "episodes  4"]
    {
        assert!(text.contains(needle), "{needle}: {text}");
    }
    let (ok, json, err) = run(&["dataset".as_ref(), "info".as_ref(), video.as_os_str(), "--json".as_ref()]);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(summary["frames"], 27);
    assert_eq!(summary["tasks"][1]["task"], "press the green button");
    let top = summary["features"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["key"] == "observation.images.top")
        .unwrap();
    assert_eq!((top["dtype"].as_str(), top["codec"].as_str()), (Some("video"), Some("av1")));
    assert_eq!(top["shape"], serde_json::json!([64, 96, 3]));

    let images = fixtures().join("lerobot/v21");
    let (ok, text, err) = run(&["dataset".as_ref(), "info".as_ref(), images.as_os_str()]);
    assert!(ok && text.contains("v2.1") && text.contains("encoded in parquet"), "{text}{err}");
}

#[test]
fn frames_are_written_as_the_reader_decodes_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames");
    let dataset = fixtures().join("lerobot_video/v21_av1");
    let (ok, text, err) = run(&[
        "dataset".as_ref(),
        "frames".as_ref(),
        dataset.as_os_str(),
        "--episode".as_ref(),
        "2".as_ref(),
        "--frames".as_ref(),
        "3..6".as_ref(),
        "--feature".as_ref(),
        "observation.images.top".as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(ok, "{text}{err}");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    let index = index.as_array().unwrap();
    assert_eq!(index.len(), 3);
    let bytes = std::fs::read(fixtures().join("lerobot_video/v21_av1.reference.safetensors")).unwrap();
    let reference = SafeTensors::deserialize(&bytes).unwrap();
    let lerobot = reference.tensor("observation.images.top/episode_2").unwrap();
    let per = 64 * 96 * 3;
    for (entry, frame) in index.iter().zip(3..6) {
        assert_eq!((entry["episode"].as_u64(), entry["frame"].as_u64()), (Some(2), Some(frame as u64)));
        assert!((entry["timestamp"].as_f64().unwrap() - frame as f64 / 10.0).abs() < 1e-6);
        let png = image::open(out.join(entry["file"].as_str().unwrap())).unwrap().to_rgb8();
        assert_eq!((png.height(), png.width()), (64, 96), "as recorded, before resizing");
        let want = &lerobot.data()[frame * per..(frame + 1) * per];
        let worst = png.as_raw().iter().zip(want).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
        assert!(worst <= 2, "frame {frame}: {worst} levels from lerobot's decoder");
    }
    // Images stored in parquet come out the same way.
    let images = dir.path().join("images");
    let image_dataset = fixtures().join("lerobot/v30");
    let (ok, _, err) = run(&[
        "dataset".as_ref(),
        "frames".as_ref(),
        image_dataset.as_os_str(),
        "--episode".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        images.as_os_str(),
    ]);
    assert!(ok, "{err}");
    assert_eq!(std::fs::read_dir(images.join("observation.images.top")).unwrap().count(), 4);
}

#[test]
fn bad_flags_are_refused_in_one_line_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = fixtures().join("lerobot_video/v30_av1");
    let taken = dir.path().join("taken");
    std::fs::create_dir(&taken).unwrap();
    std::fs::write(taken.join("keep.txt"), "mine").unwrap();
    let a_file = dir.path().join("a_file");
    std::fs::write(&a_file, "x").unwrap();
    let fresh = dir.path().join("fresh");
    let cases: [(&[&str], &Path, &str); 8] = [
        (&["--episode", "9"], &fresh, "no such episode"),
        (&["--episode", "1", "--frames", "4..2"], &fresh, "--frames"),
        (&["--episode", "1", "--frames", "0..99"], &fresh, "frames 0..5"),
        (&["--episode", "1", "--frames", "a..b"], &fresh, "not a frame number"),
        (&["--episode", "1", "--feature", "observation.images.side"], &fresh, "no such feature"),
        (&["--episode", "1", "--feature", "observation.state"], &fresh, "not an image"),
        (&["--episode", "1"], &taken, "not empty"),
        (&["--episode", "1", "--tolerance-s=-1"], &fresh, "tolerance"),
    ];
    for (flags, out, needle) in cases {
        let mut args: Vec<&std::ffi::OsStr> =
            vec!["dataset".as_ref(), "frames".as_ref(), dataset.as_os_str()];
        args.extend(flags.iter().map(|f| f.as_ref() as &std::ffi::OsStr));
        args.extend(["--out".as_ref(), out.as_os_str()]);
        let (ok, _, err) = run(&args);
        assert!(!ok && err.contains(needle), "{flags:?}: {err}");
        assert!(err.trim().lines().count() <= 3, "{flags:?}: short: {err}");
        assert!(!fresh.exists(), "{flags:?}: nothing written");
    }
    assert_eq!(std::fs::read_to_string(taken.join("keep.txt")).unwrap(), "mine");
    let (ok, _, err) = run(&[
        "dataset".as_ref(),
        "frames".as_ref(),
        dataset.as_os_str(),
        "--episode".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        a_file.as_os_str(),
    ]);
    assert!(!ok && err.contains("a_file"), "{err}");
    assert_eq!(std::fs::read_to_string(&a_file).unwrap(), "x");
    let missing = dir.path().join("nowhere");
    let (ok, _, err) = run(&["dataset".as_ref(), "info".as_ref(), missing.as_os_str()]);
    assert!(!ok && err.contains("nowhere") && err.contains("info.json"), "{err}");
}
