//! Camera-stream decoding throughput: every frame of a file in order (how robofl reads a
//! dataset: once per run), and single frames at random positions (the cost per frame of
//! decoding on demand, as lerobot's `__getitem__` does), plus decoding and resizing to the
//! model's view (what loading a dataset costs per frame).
//!
//!     bench/video/run.sh        # makes the videos with lerobot's encoder, runs this
//!                               # and lerobot's decoders on the same files
//!     ROBOFL_VIDEO_BENCH_DIR=DIR cargo bench -p robofl-lerobot --bench video_decode
//!
//! DIR holds `<codec>_<size>.mp4` (`bench/video/make_videos.py`). Without it, the
//! committed test streams (80 × 48) are timed. Prints one JSON line per case. Not a
//! test; asserts nothing.

use std::path::PathBuf;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robofl_lerobot::sampler::fit_view;
use robofl_lerobot::video::VideoStream;

/// Median of `runs` timings of `f`, in seconds.
fn median(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[runs / 2]
}

fn main() {
    let dir = std::env::var_os("ROBOFL_VIDEO_BENCH_DIR").map(PathBuf::from);
    let files: Vec<PathBuf> = match &dir {
        Some(d) => {
            let mut f: Vec<PathBuf> = std::fs::read_dir(d)
                .expect("ROBOFL_VIDEO_BENCH_DIR")
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "mp4"))
                .collect();
            f.sort();
            f
        }
        None => {
            let streams =
                PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_video/streams");
            vec![streams.join("av1_gop12.mp4"), streams.join("h264_bframes.mp4")]
        }
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    for file in files {
        let name = file.file_stem().unwrap().to_string_lossy().to_string();
        let stream = match VideoStream::open(&file) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("{name}: {e}");
                continue;
            }
        };
        let n = stream.frames();
        let all: Vec<usize> = (0..n).collect();
        if let Err(e) = stream.decode(&[0], |_, _| ()) {
            eprintln!("{name}: {e}");
            continue;
        }
        let sequential = median(3, || stream.decode(&all, |_, img| drop(std::hint::black_box(img))).unwrap());
        let with_resize = median(3, || {
            stream.decode(&all, |_, img| drop(std::hint::black_box(fit_view(&img, 224)))).unwrap()
        });
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let picks: Vec<usize> = (0..20).map(|_| rng.gen_range(0..n)).collect();
        let random = median(3, || {
            for &p in &picks {
                stream.decode(&[p], |_, img| drop(std::hint::black_box(img))).unwrap();
            }
        });
        println!(
            "{{\"file\": \"{name}\", \"codec\": \"{}\", \"size\": \"{}x{}\", \"frames\": {n}, \"threads\": {threads}, \
             \"sequential_fps\": {:.0}, \"sequential_and_resize_224_fps\": {:.0}, \"random_access_fps\": {:.0}}}",
            stream.codec.name(),
            stream.height,
            stream.width,
            n as f64 / sequential,
            n as f64 / with_resize,
            picks.len() as f64 / random,
        );
    }
}
