//! Files that are either whole or absent: every file robofl writes goes through here.

use std::path::{Path, PathBuf};

/// Write `bytes` to `file` through a synced temporary sibling and a rename.
pub fn write_atomically(file: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = file.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir)?;
        }
    }
    let mut tmp = file.as_os_str().to_owned();
    tmp.push(format!(".tmp-{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        // On disk before the rename makes it visible: a power loss cannot leave an empty
        // file under the final name.
        f.sync_all()?;
    }
    std::fs::rename(&tmp, file)
}
