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
