//! The video decoder against the frames PyAV (lerobot's `pyav` backend) decodes from the
//! same streams (`tests/fixtures/lerobot_video/make_streams.py` made both): every frame,
//! frames reached by seeking, timestamps, and damaged files.
//!
//! Bounds: H.264 goes through FFmpeg, which converts to RGB as PyAV does: identical.
//! AV1 is converted by our own arithmetic: at most 2 levels of 255 from swscale's.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_lerobot::video::VideoStream;
use safetensors::SafeTensors;

mod common;

const STREAMS: [(&str, u8); 2] = [("av1_gop12", 2), ("h264_bframes", 0)];

/// The streams this machine can decode (H.264 needs the ffmpeg program).
fn streams_here() -> Vec<(&'static str, u8)> {
    let h264 = common::h264_checks();
    STREAMS.into_iter().filter(|(name, _)| h264 || !name.starts_with("h264")).collect()
}

fn streams() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_video/streams")
}

struct Reference {
    frames: Vec<u8>,
    per_frame: usize,
    pts: Vec<f64>,
}

fn reference(name: &str) -> Reference {
    let bytes = std::fs::read(streams().join("streams.reference.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let frames = st.tensor(name).unwrap();
    let pts = st.tensor(&format!("{name}/pts_seconds")).unwrap();
    Reference {
        frames: frames.data().to_vec(),
        per_frame: frames.shape()[1] * frames.shape()[2] * 3,
        pts: pts.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
    }
}

fn decode(stream: &VideoStream, wanted: &[usize]) -> Vec<(usize, Vec<u8>)> {
    let mut out = Vec::new();
    stream.decode(wanted, |p, img| out.push((p, img.into_raw()))).unwrap();
    out.sort_by_key(|(p, _)| *p);
    out
}

fn max_abs(a: &[u8], b: &[u8]) -> u8 {
    a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0)
}

#[test]
fn every_frame_and_timestamp_matches_pyav() {
    for (name, bound) in streams_here() {
        let stream = VideoStream::open(&streams().join(format!("{name}.mp4"))).unwrap();
        let want = reference(name);
        assert_eq!(stream.timestamps.len(), want.pts.len(), "{name}");
        for (a, b) in stream.timestamps.iter().zip(&want.pts) {
            assert!((a - b).abs() < 1e-9, "{name}: timestamp {a} vs PyAV's {b}");
        }
        let all: Vec<usize> = (0..stream.frames()).collect();
        let got = decode(&stream, &all);
        assert_eq!(got.len(), stream.frames(), "{name}: every frame once");
        for (p, frame) in &got {
            let reference = &want.frames[p * want.per_frame..(p + 1) * want.per_frame];
            let diff = max_abs(frame, reference);
            assert!(diff <= bound, "{name} frame {p}: max abs difference {diff} > {bound}");
        }
    }
}

#[test]
fn frames_reached_by_seeking_equal_those_of_a_full_decode() {
    for (name, _) in streams_here() {
        let stream = VideoStream::open(&streams().join(format!("{name}.mp4"))).unwrap();
        let all: Vec<usize> = (0..stream.frames()).collect();
        let full = decode(&stream, &all);
        // Mid-GOP frames, out of order and repeated, across two GOPs with a gap.
        let some = decode(&stream, &[27, 5, 13, 5, 29]);
        assert_eq!(some.iter().map(|(p, _)| *p).collect::<Vec<_>>(), [5, 13, 27, 29], "{name}");
        for (p, frame) in &some {
            assert_eq!(frame, &full[*p].1, "{name} frame {p}");
        }
        assert!(stream.decode(&[stream.frames()], |_, _| ()).is_err(), "{name}: past the end");
    }
}

#[test]
fn lookup_picks_the_nearest_frame_within_tolerance() {
    let stream = VideoStream::open(&streams().join("av1_gop12.mp4")).unwrap();
    let fps = 15.0;
    assert_eq!(stream.lookup(0.0, 1e-4), Ok(0));
    assert_eq!(stream.lookup(10.0 / fps + 5e-5, 1e-4), Ok(10));
    assert_eq!(stream.lookup(10.0 / fps - 5e-5, 1e-4), Ok(10));
    // Half a frame off: outside lerobot's default tolerance, inside a loose one.
    let off = 10.0 / fps + 0.4 / fps;
    let nearest = stream.lookup(off, 1e-4).unwrap_err();
    assert!((nearest - 10.0 / fps).abs() < 1e-9);
    assert_eq!(stream.lookup(off, 0.5 / fps), Ok(10));
    // Past the last frame.
    assert!(stream.lookup(30.0 / fps, 1e-4).is_err());
    assert!(stream.lookup(-1.0, 1e-4).is_err());
}

/// Open and decode everything; the error, if any. Must never panic.
fn try_all(file: &Path) -> Result<(), String> {
    let stream = VideoStream::open(file).map_err(|e| e.to_string())?;
    let all: Vec<usize> = (0..stream.frames()).collect();
    stream.decode(&all, |_, _| ()).map_err(|e| e.to_string())
}

#[test]
fn truncated_streams_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    for (name, _) in streams_here() {
        let bytes = std::fs::read(streams().join(format!("{name}.mp4"))).unwrap();
        for cut in (1..16).map(|k| bytes.len() * k / 16) {
            let file = dir.path().join(format!("{name}-{cut}.mp4"));
            std::fs::write(&file, &bytes[..cut]).unwrap();
            let err = try_all(&file).expect_err("a truncated file decodes");
            assert!(err.contains(&file.display().to_string()), "{err}");
        }
    }
}

/// A box smaller than its own header made the demuxer (re_mp4 0.5) read the same header
/// forever; now the file is refused, naming it.
#[test]
fn a_box_smaller_than_its_header_is_refused_not_looped_on() {
    let dir = tempfile::tempdir().unwrap();
    for (name, _) in STREAMS {
        let bytes = std::fs::read(streams().join(format!("{name}.mp4"))).unwrap();
        let stbl = bytes.windows(4).position(|w| w == b"stbl").expect("a sample table") - 4;
        for claimed in [0u32, 4] {
            let mut damaged = bytes.clone();
            // The sample table's first child becomes a box of a type the demuxer skips,
            // claiming 0 or 4 bytes.
            damaged[stbl + 8..stbl + 12].copy_from_slice(&claimed.to_be_bytes());
            damaged[stbl + 12..stbl + 16].copy_from_slice(b"junk");
            let file = dir.path().join(format!("{name}-{claimed}.mp4"));
            std::fs::write(&file, &damaged).unwrap();
            let Err(err) = VideoStream::open(&file) else { panic!("{name}: a damaged index opens") };
            assert!(err.to_string().contains(&file.display().to_string()), "{err}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(48), failure_persistence: None, ..ProptestConfig::with_cases(48) })]

    #[test]
    fn damaged_bytes_never_panic_and_errors_name_the_file(
        which in 0usize..STREAMS.len(),
        at in 0.0f64..1.0,
        len in 1usize..64,
        xor in 1u8..=255,
    ) {
        // Damage must be found whether or not ffmpeg is here: without it, H.264 fails at
        // the decoder's start, which is an error that names the file too.
        let (name, _) = STREAMS[which];
        let mut bytes = std::fs::read(streams().join(format!("{name}.mp4"))).unwrap();
        let start = ((bytes.len() - 1) as f64 * at) as usize;
        let end = (start + len).min(bytes.len());
        for b in &mut bytes[start..end] {
            *b ^= xor;
        }
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("damaged.mp4");
        std::fs::write(&file, &bytes).unwrap();
        if let Err(err) = try_all(&file) {
            prop_assert!(err.contains(&file.display().to_string()), "{}", err);
        }
    }
}

#[test]
fn one_batch_over_several_files_decodes_what_each_file_alone_does() {
    use robofl_lerobot::video::{decode_many, DecodeJob};
    let names: Vec<&str> = streams_here().iter().map(|(n, _)| *n).collect();
    let opened: Vec<VideoStream> = names
        .iter()
        .chain(&names)
        .map(|n| VideoStream::open(&streams().join(format!("{n}.mp4"))).unwrap())
        .collect();
    let wanted: Vec<Vec<usize>> = (0..opened.len()).map(|j| vec![3 + j, 17, 29 - j, 12]).collect();
    let jobs: Vec<DecodeJob> =
        opened.iter().zip(&wanted).map(|(stream, wanted)| DecodeJob { stream, wanted }).collect();
    let mut batched = Vec::new();
    decode_many(&jobs, |j, p, img| batched.push((j, p, img.into_raw()))).unwrap();
    batched.sort_by_key(|(j, p, _)| (*j, *p));
    let mut alone = Vec::new();
    for (j, (stream, wanted)) in opened.iter().zip(&wanted).enumerate() {
        alone.extend(decode(stream, wanted).into_iter().map(|(p, img)| (j, p, img)));
    }
    assert_eq!(batched.len(), alone.len());
    assert!(batched == alone, "batched frames differ from single-file decoding");
}
