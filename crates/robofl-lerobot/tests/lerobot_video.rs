//! Video datasets written by the real `lerobot` (v3.0 by lerobot 0.4.4, v2.1 by 0.3.3;
//! AV1, lerobot's default codec, and H.264; `tests/fixtures/lerobot_video/make_fixture.py`)
//! decoded frame by frame and compared with what lerobot's own dataset returned for the
//! same frames (torchcodec, its default decoder), then damaged copies refused.
//!
//! Bound: H.264 is decoded and converted by FFmpeg, as lerobot's decoders do: identical
//! (0). AV1 is decoded by dav1d's algorithms, bit-exact in YUV, and converted to RGB by
//! our own arithmetic where swscale uses fixed point: at most 2 levels (of 255) apart.

use std::path::Path;

use robofl_data::frames::EpisodeFrames;
use robofl_data::suite::View;
use robofl_data::FrameSpec;
use robofl_lerobot::{load_demonstrations, DatasetConfig, LeRobotDataset};
use safetensors::SafeTensors;

mod common;
use common::{copy_from, h264_checks, video_fixtures};

const DATASETS: [(&str, u8); 4] = [("v30_av1", 2), ("v21_av1", 2), ("v30_h264", 0), ("v21_h264", 0)];

/// The fixtures this machine can decode (H.264 needs the ffmpeg program).
fn datasets() -> Vec<(&'static str, u8)> {
    let h264 = h264_checks();
    DATASETS.into_iter().filter(|(name, _)| h264 || !name.ends_with("h264")).collect()
}
const CAMERAS: [&str; 2] = ["observation.images.top", "observation.images.wrist"];

fn all_frames(ds: &LeRobotDataset, key: &str) -> Vec<Vec<Vec<u8>>> {
    let episodes: Vec<usize> = (0..ds.episodes.len()).collect();
    let frames = ds.read_episodes(&episodes, &["observation.state"], &CAMERAS).unwrap();
    ds.decode_view(&frames, key, 1e-4, |img| img.into_raw()).unwrap()
}

#[test]
fn every_frame_matches_lerobots_decoder() {
    for (name, bound) in datasets() {
        let ds = LeRobotDataset::open(&video_fixtures().join(name)).unwrap();
        let bytes = std::fs::read(video_fixtures().join(format!("{name}.reference.safetensors"))).unwrap();
        let reference = SafeTensors::deserialize(&bytes).unwrap();
        for key in CAMERAS {
            let decoded = all_frames(&ds, key);
            assert_eq!(decoded.len(), 4, "{name}");
            let mut worst = 0u8;
            for (e, episode) in decoded.iter().enumerate() {
                let want = reference.tensor(&format!("{key}/episode_{e}")).unwrap();
                assert_eq!(want.shape()[0], episode.len(), "{name} {key} episode {e}: frame count");
                let per = want.shape()[1] * want.shape()[2] * 3;
                for (t, frame) in episode.iter().enumerate() {
                    let w = &want.data()[t * per..(t + 1) * per];
                    assert_eq!(frame.len(), per, "{name} {key} episode {e} frame {t}: size");
                    worst = worst.max(frame.iter().zip(w).map(|(a, b)| a.abs_diff(*b)).max().unwrap());
                }
            }
            assert!(worst <= bound, "{name} {key}: max abs pixel difference {worst} > {bound}");
        }
    }
}

#[test]
fn video_datasets_train_like_image_datasets() {
    for (name, _) in datasets() {
        let root = video_fixtures().join(name);
        let spec = FrameSpec {
            image_size: 32,
            views: vec![Some(View::Top), Some(View::Wrist)],
            history_stride: 2,
            chunk: 4,
            state_dim: 6,
            action_dim: 5,
        };
        let config = DatasetConfig { path: root.display().to_string(), ..DatasetConfig::default() };
        let loaded = load_demonstrations(&config, &spec, None).unwrap();
        assert_eq!(loaded.demonstrations.len(), 4);
        for (demo, frames) in loaded.demonstrations.iter().zip([7, 5, 9, 6]) {
            let EpisodeFrames::Recorded(r) = &demo.frames else { panic!("recorded frames") };
            assert_eq!(r.states.len(), frames);
            for view in &r.views {
                let view = view.as_ref().unwrap();
                assert_eq!(view.len(), frames);
                assert!(view.iter().all(|img| img.len() == 32 * 32 * 3));
            }
        }
        // The bound on decoded frames is checked before decoding.
        let tight = DatasetConfig { frame_memory_mib: 0, ..config.clone() };
        let err = load_demonstrations(&tight, &spec, None).err().unwrap().to_string();
        assert!(err.contains("frame_memory_mib"), "{err}");
        for bad in [0.0, -1.0, f64::NAN, 5.0] {
            let c = DatasetConfig { tolerance_s: bad, ..config.clone() };
            let err = load_demonstrations(&c, &spec, None).err().unwrap().to_string();
            assert!(err.contains("tolerance_s"), "{err}");
        }
    }
}

fn load_error(root: &Path) -> String {
    match LeRobotDataset::open(root) {
        Err(e) => e.to_string(),
        Ok(ds) => {
            let episodes: Vec<usize> = (0..ds.episodes.len()).collect();
            let frames = match ds.read_episodes(&episodes, &[], &CAMERAS) {
                Ok(f) => f,
                Err(e) => return e.to_string(),
            };
            let mut out = String::new();
            for key in CAMERAS {
                if let Err(e) = ds.decode_view(&frames, key, 1e-4, |_| ()) {
                    out = e.to_string();
                    break;
                }
            }
            assert!(!out.is_empty(), "{}: damaged dataset was accepted", root.display());
            out
        }
    }
}

#[test]
fn damaged_videos_are_each_refused_naming_file_and_feature() {
    let streams = video_fixtures().join("streams");
    for (name, _) in datasets() {
        let v30 = name.starts_with("v30");
        let video = |root: &Path, episode: usize| {
            if v30 {
                root.join("videos/observation.images.top/chunk-000/file-000.mp4")
            } else {
                root.join(format!("videos/chunk-000/observation.images.top/episode_{episode:06}.mp4"))
            }
        };
        let names_file = |err: &str, file: &Path| {
            err.contains(&file.display().to_string()) && err.contains("observation.images.top")
        };

        let truncated = copy_from(&video_fixtures(), name);
        let file = video(truncated.path(), 2);
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, &bytes[..bytes.len() * 2 / 3]).unwrap();
        let err = load_error(truncated.path());
        assert!(names_file(&err, &file), "{name} truncated: {err}");

        let corrupt = copy_from(&video_fixtures(), name);
        let file = video(corrupt.path(), 2);
        let mut bytes = std::fs::read(&file).unwrap();
        // Overwrite the middle of the frame data (the index stays intact).
        let n = bytes.len();
        for b in &mut bytes[n / 2..n / 2 + n / 8] {
            *b = b.wrapping_mul(31).wrapping_add(7);
        }
        std::fs::write(&file, &bytes).unwrap();
        let err = load_error(corrupt.path());
        assert!(names_file(&err, &file), "{name} corrupt: {err}");

        let missing = copy_from(&video_fixtures(), name);
        let file = video(missing.path(), 1);
        std::fs::remove_file(&file).unwrap();
        let err = load_error(missing.path());
        assert!(names_file(&err, &file) && err.contains("cannot open"), "{name} missing: {err}");

        let hevc = copy_from(&video_fixtures(), name);
        let file = video(hevc.path(), 0);
        std::fs::copy(streams.join("hevc.mp4"), &file).unwrap();
        let err = load_error(hevc.path());
        assert!(names_file(&err, &file) && err.contains("HEVC"), "{name} hevc: {err}");

        let yuv444 = copy_from(&video_fixtures(), name);
        let file = video(yuv444.path(), 0);
        std::fs::copy(streams.join("av1_yuv444.mp4"), &file).unwrap();
        let err = load_error(yuv444.path());
        assert!(names_file(&err, &file) && err.contains("yuv444p"), "{name} yuv444: {err}");

        // A video shorter than its episodes. v2.1: episode 2 (9 frames) given episode 1's
        // 5-frame video; v3.0: the packed file replaced by one episode's 7 frames.
        let short = copy_from(&video_fixtures(), name);
        let (file, episode, at) = if v30 {
            let single = video_fixtures().join(name.replace("v30", "v21"));
            let file = video(short.path(), 0);
            std::fs::copy(single.join("videos/chunk-000/observation.images.top/episode_000000.mp4"), &file)
                .unwrap();
            (file, "episode 1", "t = 0.7")
        } else {
            std::fs::copy(video(short.path(), 1), video(short.path(), 2)).unwrap();
            (video(short.path(), 2), "episode 2", "t = 0.5")
        };
        let err = load_error(short.path());
        assert!(names_file(&err, &file) && err.contains(episode) && err.contains(at), "{name} short: {err}");
    }
}
