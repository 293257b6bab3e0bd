//! What the LeRobot tests share: the committed fixtures and writable copies of them.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// `tests/fixtures/lerobot/` (datasets written by the real `lerobot`).
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot")
}

/// A writable copy of fixture `dir` (`v30`, `v21`), removed when dropped.
pub fn copy(dir: &str) -> tempfile::TempDir {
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
    walk(&fixtures().join(dir), tmp.path());
    tmp
}
