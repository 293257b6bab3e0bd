//! What the LeRobot tests share: the committed fixtures and writable copies of them.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// `tests/fixtures/lerobot/` (datasets written by the real `lerobot`).
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot")
}

/// `tests/fixtures/lerobot_video/` (video datasets written by the real `lerobot`, and
/// single streams).
pub fn video_fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_video")
}

/// A writable copy of fixture `dir` (`v30`, `v21`), removed when dropped.
pub fn copy(dir: &str) -> tempfile::TempDir {
    copy_from(&fixtures(), dir)
}

/// A writable copy of `root/dir`, removed when dropped.
pub fn copy_from(root: &Path, dir: &str) -> tempfile::TempDir {
    fn walk(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            let target = to.join(e.file_name());
            if e.path().is_dir() {
                walk(&e.path(), &target);
            } else {
                std::fs::copy(e.path(), target).unwrap();
            }
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    walk(&root.join(dir), tmp.path());
    tmp
}

/// Whether the H.264 checks can run: the ffmpeg program decodes H.264 (docs/video.md).
/// Without it they are skipped with a notice, unless `ROBOFL_REQUIRE_FFMPEG` is set (CI
/// installs ffmpeg and sets it), where its absence fails the test.
pub fn h264_checks() -> bool {
    let program = std::env::var_os("ROBOFL_FFMPEG").unwrap_or_else(|| "ffmpeg".into());
    let found = std::process::Command::new(&program)
        .arg("-version")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !found {
        assert!(
            std::env::var_os("ROBOFL_REQUIRE_FFMPEG").is_none(),
            "ROBOFL_REQUIRE_FFMPEG is set but {} cannot be run",
            program.to_string_lossy()
        );
        eprintln!("NOTE: H.264 checks skipped: the ffmpeg program is not on PATH (.ci/run installs it)");
    }
    found
}
