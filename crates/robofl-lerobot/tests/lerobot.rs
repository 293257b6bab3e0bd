//! The fixture datasets written by the real `lerobot` package (v3.0 by lerobot 0.4.4,
//! v2.1 by lerobot 0.3.3; `tests/fixtures/lerobot/make_fixture.py`) read back field by
//! field, and malformed copies of them each refused with one clear error.

use std::path::Path;

use robofl_data::frames::EpisodeFrames;
use robofl_data::io::{ActionMode, Normalization};
use robofl_data::suite::View;
use robofl_data::FrameSpec;
use robofl_lerobot::meta::Version;
use robofl_lerobot::{load_demonstrations, DatasetConfig, LeRobotDataset};
use serde_json::Value;

mod common;
use common::{copy, fixtures};

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join("expected.json")).unwrap()).unwrap()
}

/// The closed-form image of make_fixture.py.
fn image(e: usize, t: usize, size: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(size * size * 3);
    for y in 0..size {
        for x in 0..size {
            out.push(((x * 10 + e * 40) % 256) as u8);
            out.push(((y * 10 + t * 30) % 256) as u8);
            out.push((17 * e + t) as u8);
        }
    }
    out
}

fn floats(v: &Value) -> Vec<Vec<f32>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect())
        .collect()
}

fn spec(image_size: usize) -> FrameSpec {
    FrameSpec {
        image_size,
        views: vec![Some(View::Top), None],
        history_stride: 2,
        chunk: 4,
        state_dim: 6,
        action_dim: 5,
    }
}

fn config(root: &Path) -> DatasetConfig {
    DatasetConfig { path: root.display().to_string(), ..DatasetConfig::default() }
}

#[test]
fn both_versions_read_back_what_lerobot_wrote() {
    let want = expected();
    for (dir, version) in [("v30", Version::V30), ("v21", Version::V21)] {
        let ds = LeRobotDataset::open(&fixtures().join(dir)).unwrap();
        assert_eq!(ds.version, version);
        assert_eq!(ds.info.fps, 10.0);
        assert_eq!(ds.info.robot_type.as_deref(), Some("fixture"));
        assert_eq!(ds.info.chunks_size, 1000);
        assert_eq!(ds.info.features["action"].dtype, "float32");
        assert_eq!(ds.info.features["action"].names, Some(serde_json::json!(["dx", "dy", "grip"])));
        assert_eq!((ds.info.total_episodes, ds.info.total_frames), (4, 18));
        assert_eq!(ds.info.features["observation.images.top"].image_hwc(), Some((24, 24, 3)));
        assert_eq!(ds.info.features["observation.state"].shape, vec![4]);
        let tasks: Vec<String> =
            want["tasks"].as_array().unwrap().iter().map(|t| t.as_str().unwrap().to_string()).collect();
        assert_eq!(ds.tasks, tasks, "{dir}");
        let episodes = want["episodes"].as_array().unwrap();
        assert_eq!(ds.episodes.len(), episodes.len());
        let all: Vec<usize> = (0..episodes.len()).collect();
        let frames =
            ds.read_episodes(&all, &["observation.state", "action"], &["observation.images.top"]).unwrap();
        let mut all_states = Vec::new();
        for (e, (meta, got)) in episodes.iter().zip(&frames).enumerate() {
            let n = meta["frames"].as_u64().unwrap() as usize;
            assert_eq!(ds.episodes[e].length, n);
            assert_eq!(ds.episodes[e].tasks, vec![meta["task"].as_str().unwrap().to_string()]);
            assert_eq!(got.frame_index, (0..n).collect::<Vec<_>>());
            let first: usize = episodes[..e].iter().map(|m| m["frames"].as_u64().unwrap() as usize).sum();
            assert_eq!(got.index, (first..first + n).collect::<Vec<_>>(), "{dir} global frame index");
            for (t, ts) in got.timestamp.iter().enumerate() {
                assert!((ts - t as f64 / 10.0).abs() < 1e-6, "{dir} episode {e} timestamp {t}: {ts}");
            }
            let task = tasks.iter().position(|t| t == meta["task"].as_str().unwrap()).unwrap();
            assert!(got.task_index.iter().all(|&t| t == task));
            assert_eq!(got.vectors["observation.state"], floats(&meta["state"]), "{dir} episode {e} state");
            assert_eq!(got.vectors["action"], floats(&meta["action"]), "{dir} episode {e} action");
            for (t, png) in got.images["observation.images.top"].iter().enumerate() {
                let decoded = image::load_from_memory(png).unwrap().to_rgb8().into_raw();
                assert_eq!(decoded, image(e, t, 24), "{dir} episode {e} frame {t} image");
            }
            all_states.extend(floats(&meta["state"]));
        }
        // stats.json (v3.0) or pooled episodes_stats.jsonl (v2.1) describe the same frames.
        let s = robofl_data::io::FeatureStats::of(&all_states);
        let got = &ds.stats["observation.state"];
        for i in 0..4 {
            assert!(
                (got.mean[i] - s.mean[i]).abs() < 1e-4,
                "{dir} mean {i}: {} vs {}",
                got.mean[i],
                s.mean[i]
            );
            assert!((got.std[i] - s.std[i]).abs() < 1e-4, "{dir} std {i}: {} vs {}", got.std[i], s.std[i]);
            assert_eq!((got.min[i], got.max[i]), (s.min[i], s.max[i]));
        }
    }
}

#[test]
fn demonstrations_carry_normalized_states_chunks_and_masked_slots() {
    let want = expected();
    let ep0 = &want["episodes"][0];
    let loaded = load_demonstrations(&config(&fixtures().join("v30")), &spec(24), None).unwrap();
    assert_eq!(loaded.demonstrations.len(), 4);
    let d = &loaded.demonstrations[0];
    assert_eq!(d.instruction, "push the red block to the left");
    let EpisodeFrames::Recorded(r) = &d.frames else { panic!("recorded frames") };
    assert!(r.views[1].is_none(), "the model's masked slot stays masked");
    let raw = floats(&ep0["state"]);
    let io = &loaded.io;
    assert_eq!(r.states[2], io.normalize_state(&raw[2]));
    let manual: Vec<f32> =
        (0..4).map(|i| (raw[2][i] - io.state_stats.mean[i]) / (io.state_stats.std[i] + 1e-8)).collect();
    assert_eq!(r.states[2], manual);
    let f = spec(24).frame(d, 3);
    assert_eq!(f.action_valid, vec![true, true, false, false], "episode 0 has 5 frames");
    assert_eq!(f.observation.state.len(), 6);
    assert_eq!(&f.observation.state[..4], &r.states[3][..]);
    assert_eq!(&f.observation.state[4..], &[0.0, 0.0], "state padded to the model width");
    let a3 = io.action_to_model(&floats(&ep0["action"])[3], &raw[3]);
    assert_eq!(&f.actions[..3], &a3[..]);
    assert_eq!(&f.actions[3..5], &[0.0, 0.0], "action padded to the model width");
    assert_eq!(f.observation.views[0], Some(image(0, 3, 24)));
    assert_eq!(f.observation.past_views[0], Some(image(0, 1, 24)), "history stride 2");
    assert_eq!(f.future_views[0], Some(image(0, 4, 24)), "future clamps to the last frame");
    assert_eq!(io.image_keys, vec![Some("observation/images/top".to_string()), None]);
    assert_eq!((io.state_dim, io.action_dim), (4, 3));

    // Resized to a smaller model view; task-silo selection by task name.
    let tasks = vec!["press the green button".to_string()];
    let silo = load_demonstrations(&config(&fixtures().join("v21")), &spec(12), Some(&tasks)).unwrap();
    assert_eq!(silo.demonstrations.len(), 2);
    assert!(silo.demonstrations.iter().all(|d| d.instruction == tasks[0]));
    let EpisodeFrames::Recorded(r) = &silo.demonstrations[0].frames else { panic!() };
    assert_eq!(r.views[0].as_ref().unwrap()[0].len(), 12 * 12 * 3);
    let err = load_demonstrations(&config(&fixtures().join("v21")), &spec(12), Some(&["fly".to_string()]))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("'fly'") && err.contains("task table"), "{err}");
}

#[test]
fn delta_min_max_actions_are_relative_to_the_state() {
    let c = DatasetConfig {
        actions: ActionMode::Delta,
        normalization: Normalization::MinMax,
        delta_dims: 2,
        ..config(&fixtures().join("v30"))
    };
    let loaded = load_demonstrations(&c, &spec(24), None).unwrap();
    let want = expected();
    let raw_s = floats(&want["episodes"][1]["state"]);
    let raw_a = floats(&want["episodes"][1]["action"]);
    let io = &loaded.io;
    let rel = io.relative(&raw_a[2], &raw_s[2]);
    assert_eq!(rel, vec![raw_a[2][0] - raw_s[2][0], raw_a[2][1] - raw_s[2][1], raw_a[2][2]]);
    assert_eq!(loaded.demonstrations[1].actions[2], io.action_to_model(&raw_a[2], &raw_s[2]));
    let all: Vec<f32> =
        loaded.demonstrations.iter().flat_map(|d| d.actions.iter().flatten().copied()).collect();
    assert!(all.iter().all(|v| (-1.0 - 1e-5..=1.0 + 1e-5).contains(v)), "min-max maps into [-1, 1]");
    let back = io.action_to_robot(&loaded.demonstrations[1].actions[2], &raw_s[2]);
    assert!(back.iter().zip(&raw_a[2]).all(|(a, b)| (a - b).abs() < 1e-5), "{back:?}");
}

/// A copy of a fixture to break.
fn edit_info(root: &Path, edit: impl FnOnce(&mut Value)) {
    let file = root.join("meta/info.json");
    let mut info: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    edit(&mut info);
    std::fs::write(&file, serde_json::to_string(&info).unwrap()).unwrap();
}

fn load_error(root: &Path) -> String {
    load_demonstrations(&config(root), &spec(24), None).err().expect("the dataset is malformed").to_string()
}

#[test]
fn malformed_datasets_give_one_clear_error_naming_file_and_field() {
    for dir in ["v30", "v21"] {
        let missing = copy(dir);
        std::fs::remove_file(missing.path().join("meta/info.json")).unwrap();
        let err = load_error(missing.path());
        assert!(err.contains("meta/info.json") && err.contains("No such file"), "{dir}: {err}");

        let shape = copy(dir);
        edit_info(shape.path(), |i| i["features"]["observation.state"]["shape"] = serde_json::json!([5]));
        let err = load_error(shape.path());
        assert!(
            err.contains(".parquet") && err.contains("observation.state") && err.contains("[5]"),
            "{dir}: {err}"
        );

        let image = copy(dir);
        edit_info(image.path(), |i| {
            i["features"]["observation.images.top"]["shape"] = serde_json::json!([32, 32, 3])
        });
        let err = load_error(image.path());
        assert!(err.contains("observation.images.top") && err.contains("24×24"), "{dir}: {err}");

        let dtype = copy(dir);
        edit_info(dtype.path(), |i| i["features"]["action"]["dtype"] = serde_json::json!("float128"));
        let err = load_error(dtype.path());
        assert!(
            err.contains("info.json") && err.contains("'action'") && err.contains("float128"),
            "{dir}: {err}"
        );

        let video = copy(dir);
        edit_info(video.path(), |i| {
            i["features"]["observation.images.top"]["dtype"] = serde_json::json!("video")
        });
        // A feature claimed as video in a dataset with no video files.
        let err = load_error(video.path());
        assert!(err.contains("video_path") && err.contains("observation.images.top"), "{dir}: {err}");

        let truncated = copy(dir);
        let data = match dir {
            "v30" => truncated.path().join("data/chunk-000/file-000.parquet"),
            _ => truncated.path().join("data/chunk-000/episode_000002.parquet"),
        };
        let bytes = std::fs::read(&data).unwrap();
        std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
        let err = load_error(truncated.path());
        assert!(err.contains(&data.display().to_string()) && err.contains("parquet"), "{dir}: {err}");
    }
}
