//! H.264 without the ffmpeg program: one error that says what to install. (Its own test
//! binary: it sets ROBOFL_FFMPEG for the whole process.)

use std::path::Path;

use robofl_lerobot::video::VideoStream;

#[test]
fn h264_without_ffmpeg_says_what_to_install() {
    // SAFETY: the only test in this binary; nothing else reads the environment meanwhile.
    unsafe { std::env::set_var("ROBOFL_FFMPEG", "/nonexistent/ffmpeg") };
    let file = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/lerobot_video/streams/h264_bframes.mp4");
    let stream = VideoStream::open(&file).unwrap();
    let err = stream.decode(&[0], |_, _| ()).unwrap_err().to_string();
    assert!(
        err.contains("h264_bframes.mp4") && err.contains("ffmpeg") && err.contains("ROBOFL_FFMPEG"),
        "{err}"
    );
    // AV1 needs no program.
    let av1 = VideoStream::open(&file.with_file_name("av1_gop12.mp4")).unwrap();
    av1.decode(&[0, 29], |_, _| ()).unwrap();
}
