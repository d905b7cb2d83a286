//! Files that hold either the old content or the new, never a mix: every file the project
//! replaces in place (policies, checkpoints, reports, plots, event files) goes through
//! [`write_atomic`].

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically and durably: to a temporary file beside it (the same
/// directory, so the rename stays on one file system), synced to disk, renamed over `path`,
/// and the directory synced so that the rename itself survives a crash. Readers see the old
/// file or the new one; a crash leaves at most a stray `.tmp` beside them.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary(path);
    write_synced(&tmp, bytes)?;
    std::fs::rename(&tmp, path)?;
    sync_parent(path)
}

/// Writes `bytes` to `path` and syncs them to disk before returning.
pub fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut file = File::create(path)?;
    file.write_all(bytes)?;
    file.sync_all()
}

/// Syncs the directory holding `path`, so that a rename or creation in it is durable.
pub fn sync_parent(path: &Path) -> std::io::Result<()> {
    match path.parent() {
        // Directories open read-only on Unix and can be synced; elsewhere this is a no-op.
        Some(dir) if !dir.as_os_str().is_empty() => {
            #[cfg(unix)]
            File::open(dir)?.sync_all()?;
            Ok(())
        }
        _ => Ok(()),
    }
}

/// `path` with `.tmp` appended to its whole name (`a.png` -> `a.png.tmp`), so two files that
/// differ only in extension never share a temporary.
pub fn temporary(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".tmp");
    PathBuf::from(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_whole_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("metahrl-fs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.json");
        write_atomic(&path, b"a longer first version").unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert!(!temporary(&path).exists());
        assert_eq!(temporary(&path), dir.join("a.json.tmp"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
