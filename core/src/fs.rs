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
    write_synced(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path)).inspect_err(|_| remove_temporary(&tmp))?;
    sync_parent(path)
}

/// Removes a temporary that a failed write left (a full disk leaves a 0-byte or partial one):
/// a stray `.tmp` says nothing true about the job, and holds the space the retry needs. Best
/// effort: the write's own error is the one to report.
pub fn remove_temporary(tmp: &Path) {
    let _ = std::fs::remove_file(tmp);
}

/// Moves a damaged `path` aside for inspection, as `<stem>.corrupt.<n>` beside it with the
/// first `n` from 1 not taken: every damaged file is kept, none overwrites another (a damaged
/// checkpoint and then its damaged previous one become `.corrupt.1` and `.corrupt.2`).
/// Returns where it went.
pub fn set_aside(path: &Path) -> std::io::Result<PathBuf> {
    let beside = path.parent().map_or_else(PathBuf::new, Path::to_path_buf);
    set_aside_in(path, &beside)
}

/// [`set_aside`] into `dir` (created if need be) instead of beside `path`: for a file whose
/// own directory is removed later (a unit's checkpoints go when the unit is done), so that
/// what was set aside outlives it. `dir` must be on the same file system as `path`.
pub fn set_aside_in(path: &Path, dir: &Path) -> std::io::Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{}: no file name", path.display()))
    })?;
    if !dir.as_os_str().is_empty() {
        std::fs::create_dir_all(dir)?;
    }
    let base = dir.join(name);
    for n in 1u32.. {
        let aside = base.with_extension(format!("corrupt.{n}"));
        // A hard link never replaces an existing file, so a number taken is skipped, not lost.
        match std::fs::hard_link(path, &aside) {
            Ok(()) => {
                std::fs::remove_file(path)?;
                sync_parent(&aside)?;
                sync_parent(path)?;
                return Ok(aside);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    unreachable!("fewer than 2^32 files are set aside in one directory under one name")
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

    #[test]
    fn a_failed_write_leaves_no_temporary() {
        let dir = tempfile_dir("tmp");
        // A rename onto a non-empty directory fails after the temporary was written.
        let path = dir.join("taken");
        std::fs::create_dir_all(path.join("inside")).unwrap();
        assert!(write_atomic(&path, b"bytes").is_err());
        assert!(!temporary(&path).exists(), "the failed write left {}", temporary(&path).display());
        // A temporary that cannot be written at all (its directory is gone) is no better.
        let gone = dir.join("no-such-dir").join("a.json");
        assert!(write_atomic(&gone, b"bytes").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn files_set_aside_are_numbered_and_never_overwritten() {
        let dir = tempfile_dir("aside");
        let (bin, prev) = (dir.join("checkpoint.bin"), dir.join("checkpoint.prev"));
        std::fs::write(&bin, b"first damaged").unwrap();
        std::fs::write(&prev, b"second damaged").unwrap();
        assert_eq!(set_aside(&bin).unwrap(), dir.join("checkpoint.corrupt.1"));
        assert_eq!(set_aside(&prev).unwrap(), dir.join("checkpoint.corrupt.2"));
        std::fs::write(&bin, b"third damaged").unwrap();
        assert_eq!(set_aside(&bin).unwrap(), dir.join("checkpoint.corrupt.3"));
        assert_eq!(std::fs::read(dir.join("checkpoint.corrupt.1")).unwrap(), b"first damaged");
        assert_eq!(std::fs::read(dir.join("checkpoint.corrupt.2")).unwrap(), b"second damaged");
        assert!(!bin.exists() && !prev.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn files_set_aside_elsewhere_are_numbered_there_and_leave_their_directory() {
        let dir = tempfile_dir("aside-in");
        let (unit, kept) = (dir.join("unit"), dir.join("kept").join("unit"));
        std::fs::create_dir_all(&unit).unwrap();
        let (bin, prev) = (unit.join("checkpoint.bin"), unit.join("checkpoint.prev"));
        std::fs::write(&bin, b"first damaged").unwrap();
        std::fs::write(&prev, b"second damaged").unwrap();
        assert_eq!(set_aside_in(&bin, &kept).unwrap(), kept.join("checkpoint.corrupt.1"));
        assert_eq!(set_aside_in(&prev, &kept).unwrap(), kept.join("checkpoint.corrupt.2"));
        // The unit's directory goes; what was set aside stays.
        std::fs::remove_dir_all(&unit).unwrap();
        assert_eq!(std::fs::read(kept.join("checkpoint.corrupt.1")).unwrap(), b"first damaged");
        assert_eq!(std::fs::read(kept.join("checkpoint.corrupt.2")).unwrap(), b"second damaged");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn tempfile_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("metahrl-fs-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
