//! A job directory's identity and its units' checkpoint files, bound to the job they belong to
//! and checked for integrity on every load.
//!
//! Why: a job id is only unique within one database. If `coordinator.redb` is lost, the next
//! job gets `job-000001` again; without a binding it would resume the dead job's checkpoints
//! and report `succeeded` with results of neither run. And a flipped bit in a checkpoint used
//! to resume silently. So:
//!
//! - every job directory holds `job-identity.json` (job id and spec digest), written when the
//!   job first runs and compared on every later run;
//! - every checkpoint carries the job id, the spec digest and the unit key, and a SHA-256 over
//!   all of its bytes. A checkpoint of another job, spec or unit is refused (an error naming
//!   the file: the data directory is not what the database says it is). A checkpoint that fails
//!   its digest is damage, not confusion: it is set aside and the unit resumes from the
//!   previous checkpoint (`checkpoint.prev`, kept at every save) or, if there is none, starts
//!   over; a unit is a pure function of its request and checkpoint, so the result is the same.
//!
//! Checkpoint layout (`checkpoint.bin`): `MAGIC` (8 bytes), SHA-256 (32) of everything after
//! it, header length (u32 LE), the JSON [`CheckpointHeader`], then the trainer's state.
//! Checkpoints of the older layout (16 bytes of iteration and env steps, then the state) carry
//! neither identity nor digest; they are treated like damaged ones (set aside with a warning,
//! the unit starts over), never trusted.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// First bytes of a checkpoint file of this layout.
pub const MAGIC: &[u8; 8] = b"MHRLCK02";
/// File name of a job directory's identity.
pub const IDENTITY_FILE: &str = "job-identity.json";
const IDENTITY_FORMAT: &str = "metahrl.job-identity.v1";

#[derive(Debug, thiserror::Error)]
pub enum JobFileError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// The file is damaged (digest mismatch, truncated, unparsable) or of an unverifiable layout.
    #[error("{path}: {reason}")]
    Corrupt { path: String, reason: String },
    /// The file is intact but belongs to another job, spec or unit.
    #[error("{path}: {reason}")]
    Foreign { path: String, reason: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JobFileError + '_ {
    move |source| JobFileError::Io { path: path.display().to_string(), source }
}

fn corrupt(path: &Path, reason: impl Into<String>) -> JobFileError {
    JobFileError::Corrupt { path: path.display().to_string(), reason: reason.into() }
}

fn foreign(path: &Path, reason: impl Into<String>) -> JobFileError {
    JobFileError::Foreign { path: path.display().to_string(), reason: reason.into() }
}

/// Whose a checkpoint or job directory is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Owner {
    pub job_id: String,
    /// [`metahrl_job::JobSpec::digest`].
    pub spec_digest: String,
}

/// `job-identity.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Identity {
    format: String,
    job_id: String,
    spec_digest: String,
}

/// Binds `job_dir` to `owner`: writes the identity file if there is none (a new job, or a
/// directory of a version before identities), else refuses a directory of another job or spec.
pub fn bind_job_dir(job_dir: &Path, owner: &Owner) -> Result<(), JobFileError> {
    let path = job_dir.join(IDENTITY_FILE);
    match std::fs::read(&path) {
        Ok(bytes) => {
            let id: Identity = serde_json::from_slice(&bytes).map_err(|e| corrupt(&path, e.to_string()))?;
            if id.format != IDENTITY_FORMAT {
                return Err(corrupt(&path, format!("format {:?}, expected {IDENTITY_FORMAT}", id.format)));
            }
            if id.job_id != owner.job_id || id.spec_digest != owner.spec_digest {
                return Err(foreign(
                    &path,
                    format!(
                        "this directory belongs to job {} (spec {}), not to job {} (spec {}): \
                         the database does not match the data directory; move the directory away",
                        id.job_id, id.spec_digest, owner.job_id, owner.spec_digest
                    ),
                ));
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(job_dir).map_err(io(job_dir))?;
            let id = Identity {
                format: IDENTITY_FORMAT.into(),
                job_id: owner.job_id.clone(),
                spec_digest: owner.spec_digest.clone(),
            };
            let bytes = serde_json::to_vec_pretty(&id).expect("plain data serialises");
            metahrl_core::fs::write_atomic(&path, &bytes).map_err(io(&path))
        }
        Err(e) => Err(io(&path)(e)),
    }
}

/// What a checkpoint says about itself.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointHeader {
    pub job_id: String,
    pub spec_digest: String,
    /// the unit key (`Unit::key` in `pipeline.rs`).
    pub unit: String,
    pub iteration: u64,
    /// The unit's env steps when the checkpoint was taken.
    pub env_steps: u64,
}

/// The bytes of a checkpoint file.
pub fn encode_checkpoint(header: &CheckpointHeader, state: &[u8]) -> Vec<u8> {
    let json = serde_json::to_vec(header).expect("plain data serialises");
    let mut body = Vec::with_capacity(4 + json.len() + state.len());
    body.extend_from_slice(&(json.len() as u32).to_le_bytes());
    body.extend_from_slice(&json);
    body.extend_from_slice(state);
    let mut out = Vec::with_capacity(MAGIC.len() + 32 + body.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&Sha256::digest(&body));
    out.extend_from_slice(&body);
    out
}

/// Parses a checkpoint file's bytes and checks them against their digest and against `owner`
/// and `unit`; errors name `path`.
pub fn decode_checkpoint(
    path: &Path,
    bytes: &[u8],
    owner: &Owner,
    unit: &str,
) -> Result<(CheckpointHeader, Vec<u8>), JobFileError> {
    let head = MAGIC.len() + 32;
    if bytes.len() < head + 4 || &bytes[..MAGIC.len()] != MAGIC {
        return Err(corrupt(path, "not a checkpoint of this version (no identity or digest)"));
    }
    let body = &bytes[head..];
    if Sha256::digest(body)[..] != bytes[MAGIC.len()..head] {
        return Err(corrupt(path, "SHA-256 mismatch: the checkpoint is damaged"));
    }
    let len = u32::from_le_bytes(body[..4].try_into().expect("4-byte slice")) as usize;
    let json = body.get(4..4 + len).ok_or_else(|| corrupt(path, "header length past the end"))?;
    let header: CheckpointHeader = serde_json::from_slice(json).map_err(|e| corrupt(path, e.to_string()))?;
    if header.job_id != owner.job_id || header.spec_digest != owner.spec_digest || header.unit != unit {
        return Err(foreign(
            path,
            format!(
                "checkpoint of job {} (spec {}) unit {}, expected job {} (spec {}) unit {unit}: refusing to resume from it",
                header.job_id, header.spec_digest, header.unit, owner.job_id, owner.spec_digest
            ),
        ));
    }
    Ok((header, body[4 + len..].to_vec()))
}

/// The previous checkpoint, kept beside `checkpoint` at every save.
pub fn previous(checkpoint: &Path) -> PathBuf {
    checkpoint.with_extension("prev")
}

/// Writes a checkpoint durably: to a temporary file, synced, then the current one becomes
/// [`previous`] and the new one takes its name. A crash between the two renames leaves only
/// the previous checkpoint, which [`load_checkpoint`] falls back to.
pub fn save_checkpoint(path: &Path, header: &CheckpointHeader, state: &[u8]) -> Result<(), JobFileError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let tmp = metahrl_core::fs::temporary(path);
    // A rename must never expose a file whose bytes are not on disk.
    metahrl_core::fs::write_synced(&tmp, &encode_checkpoint(header, state))
        .inspect_err(|_| metahrl_core::fs::remove_temporary(&tmp))
        .map_err(io(&tmp))?;
    let prev = previous(path);
    match std::fs::rename(path, &prev) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(path)(e)),
    }
    std::fs::rename(&tmp, path).inspect_err(|_| metahrl_core::fs::remove_temporary(&tmp)).map_err(io(path))?;
    metahrl_core::fs::sync_parent(path).map_err(io(path))
}

/// The newest good checkpoint of `unit` at `path` (or its [`previous`]), or None.
///
/// A damaged file is moved to `aside/*.corrupt.<n>` (kept for inspection, never read again,
/// never overwriting one set aside before: see [`metahrl_core::fs::set_aside_in`]) with a
/// warning naming it, and the next older one is tried. `aside` is outside the checkpoint's
/// directory, which goes when the unit is done: what was set aside outlives the unit. A checkpoint of another job, spec or
/// unit is an error: that is a data directory out of step with its database, which must not
/// be papered over by starting afresh.
pub fn load_checkpoint(
    path: &Path,
    aside: &Path,
    owner: &Owner,
    unit: &str,
) -> Result<Option<(CheckpointHeader, Vec<u8>)>, JobFileError> {
    for candidate in [path.to_path_buf(), previous(path)] {
        let bytes = match std::fs::read(&candidate) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(io(&candidate)(e)),
        };
        match decode_checkpoint(&candidate, &bytes, owner, unit) {
            Ok(found) => return Ok(Some(found)),
            Err(JobFileError::Corrupt { path: p, reason }) => {
                let aside = metahrl_core::fs::set_aside_in(&candidate, aside).map_err(io(&candidate))?;
                tracing::warn!(path = %p, %reason, moved_to = %aside.display(),
                    "checkpoint fails its integrity check; set aside, trying the previous one");
            }
            Err(e) => return Err(e),
        }
    }
    Ok(None)
}

/// Job directories under `data_dir/jobs` (names starting `job-`) that `known` does not
/// recognise: the database that created them is gone, or is another one.
pub fn unknown_job_dirs(data_dir: &Path, known: impl Fn(&str) -> bool) -> Result<Vec<PathBuf>, JobFileError> {
    let jobs = data_dir.join("jobs");
    let entries = match std::fs::read_dir(&jobs) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(&jobs)(e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(io(&jobs))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if name.starts_with("job-") && entry.path().is_dir() && !known(name) {
            out.push(entry.path());
        }
    }
    out.sort();
    Ok(out)
}

/// A path inside a job directory as a client names it (`FetchJobFiles.path`): relative,
/// `/`-separated, no `.`, `..` or empty components (one trailing `/` is allowed), so that it can
/// only name something under the job directory. Empty = the whole directory.
pub fn relative_path(path: &str) -> Result<PathBuf, String> {
    const MAX_LEN: usize = 1024;
    if path.len() > MAX_LEN {
        return Err(format!("longer than {MAX_LEN} bytes"));
    }
    if path.is_empty() {
        return Ok(PathBuf::new());
    }
    if path.starts_with('/') {
        return Err(format!("{path:?} is absolute; give a path relative to the job directory"));
    }
    let trimmed = path.strip_suffix('/').unwrap_or(path);
    let mut out = PathBuf::new();
    for part in trimmed.split('/') {
        if part.is_empty() || part == "." || part == ".." || part.contains(['\\', '\0']) {
            return Err(format!("{path:?} has a component {part:?}; only plain names separated by '/' are allowed"));
        }
        out.push(part);
    }
    Ok(out)
}

/// The regular files under `root/within` (a file, or a directory walked recursively), each with
/// its path relative to `root` joined by `/`, in that name's order. Symbolic links are neither
/// followed nor listed: a link could lead out of the job directory. `None` when `within` names
/// nothing there (or a link, or a name that is not UTF-8); an empty list when `within` is empty
/// and the job has no directory yet.
pub fn list_files(root: &Path, within: &Path) -> std::io::Result<Option<Vec<(String, PathBuf)>>> {
    let start = root.join(within);
    let meta = match std::fs::symlink_metadata(&start) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(within.as_os_str().is_empty().then(Vec::new));
        }
        Err(e) => return Err(e),
    };
    let Some(name) = within.to_str() else { return Ok(None) };
    let mut out = Vec::new();
    if meta.is_file() {
        out.push((name.to_owned(), start));
    } else if meta.is_dir() {
        walk(&start, name, &mut out)?;
    } else {
        return Ok(None);
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(Some(out))
}

fn walk(dir: &Path, name: &str, out: &mut Vec<(String, PathBuf)>) -> std::io::Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        // Removed since it was seen (a running job's checkpoint directory of a unit now done).
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let entry = entry?;
        let Some(part) = entry.file_name().to_str().map(str::to_owned) else {
            tracing::warn!(dir = %dir.display(), "a file name that is not UTF-8 is not listed");
            continue;
        };
        let child = if name.is_empty() { part } else { format!("{name}/{part}") };
        let kind = entry.file_type()?;
        if kind.is_file() {
            out.push((child, entry.path()));
        } else if kind.is_dir() {
            walk(&entry.path(), &child, out)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_paths_stay_inside_the_job_directory() {
        assert_eq!(relative_path("").unwrap(), PathBuf::new());
        assert_eq!(relative_path("report.md").unwrap(), PathBuf::from("report.md"));
        assert_eq!(relative_path("policies/skills/").unwrap(), PathBuf::from("policies/skills"));
        for bad in ["/etc/passwd", "..", "../job-000002", "a/../../b", "./report.md", "a//b", "a\\..\\b", "a\0b"] {
            assert!(relative_path(bad).is_err(), "{bad:?}");
        }
        assert!(relative_path(&"a/".repeat(600)).is_err());
    }

    #[test]
    fn files_are_listed_relative_and_sorted_without_links() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("job");
        assert_eq!(list_files(&root, Path::new("")).unwrap(), Some(Vec::new()), "a job that never ran");
        assert_eq!(list_files(&root, Path::new("report.md")).unwrap(), None);
        std::fs::create_dir_all(root.join("b/c")).unwrap();
        std::fs::write(root.join("b/c/x"), b"x").unwrap();
        std::fs::write(root.join("a"), b"a").unwrap();
        std::fs::write(dir.path().join("outside"), b"secret").unwrap();
        std::os::unix::fs::symlink(dir.path().join("outside"), root.join("link")).unwrap();
        std::os::unix::fs::symlink(dir.path(), root.join("b/dirlink")).unwrap();
        let names = |within: &str| {
            list_files(&root, Path::new(within)).unwrap().map(|l| l.into_iter().map(|(n, _)| n).collect::<Vec<_>>())
        };
        assert_eq!(names(""), Some(vec!["a".to_owned(), "b/c/x".to_owned()]));
        assert_eq!(names("b"), Some(vec!["b/c/x".to_owned()]));
        assert_eq!(names("a"), Some(vec!["a".to_owned()]));
        assert_eq!(names("link"), None, "a link is not followed");
    }

    fn owner(id: &str) -> Owner {
        Owner { job_id: id.into(), spec_digest: "d1".into() }
    }

    fn header(id: &str, unit: &str, iteration: u64) -> CheckpointHeader {
        CheckpointHeader { job_id: id.into(), spec_digest: "d1".into(), unit: unit.into(), iteration, env_steps: 99 }
    }

    #[test]
    fn a_flipped_bit_anywhere_is_caught_and_named() {
        let bytes = encode_checkpoint(&header("job-000001", "skills/+x/pretrained", 3), b"state bytes");
        let path = Path::new("/data/jobs/job-000001/checkpoints/u/checkpoint.bin");
        let (h, state) = decode_checkpoint(path, &bytes, &owner("job-000001"), "skills/+x/pretrained").unwrap();
        assert_eq!((h.iteration, h.env_steps, state.as_slice()), (3, 99, &b"state bytes"[..]));
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x10;
            let e = decode_checkpoint(path, &b, &owner("job-000001"), "skills/+x/pretrained").unwrap_err();
            assert!(matches!(e, JobFileError::Corrupt { .. }), "byte {i}: {e}");
            assert!(e.to_string().contains(&path.display().to_string()), "{e}");
        }
    }

    #[test]
    fn checkpoints_of_another_job_spec_or_unit_are_refused() {
        let path = Path::new("c.bin");
        let bytes = encode_checkpoint(&header("job-000001", "u1", 3), b"s");
        for (o, unit) in [
            (owner("job-000002"), "u1"),
            (Owner { job_id: "job-000001".into(), spec_digest: "d2".into() }, "u1"),
            (owner("job-000001"), "u2"),
        ] {
            let e = decode_checkpoint(path, &bytes, &o, unit).unwrap_err();
            assert!(matches!(e, JobFileError::Foreign { .. }), "{e}");
        }
        // The layout before identities: never trusted.
        let mut old = 3u64.to_le_bytes().to_vec();
        old.extend_from_slice(&99u64.to_le_bytes());
        old.extend_from_slice(b"state");
        assert!(matches!(decode_checkpoint(path, &old, &owner("job-000001"), "u1"), Err(JobFileError::Corrupt { .. })));
    }

    #[test]
    fn a_damaged_checkpoint_falls_back_to_the_previous_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck").join("checkpoint.bin");
        let aside = dir.path().join("set-aside").join("ck");
        let o = owner("job-000001");
        save_checkpoint(&path, &header("job-000001", "u", 1), b"one").unwrap();
        save_checkpoint(&path, &header("job-000001", "u", 2), b"two").unwrap();
        assert_eq!(load_checkpoint(&path, &aside, &o, "u").unwrap().unwrap().0.iteration, 2);
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 1] ^= 1;
        std::fs::write(&path, bytes).unwrap();
        let (h, state) = load_checkpoint(&path, &aside, &o, "u").unwrap().unwrap();
        assert_eq!((h.iteration, state.as_slice()), (1, &b"one"[..]));
        let first = aside.join("checkpoint.corrupt.1");
        assert!(first.exists(), "the damaged file is kept aside");
        let first_bytes = std::fs::read(&first).unwrap();
        // Both damaged: the unit starts over, and both damaged files are kept, numbered.
        let prev = previous(&path);
        let mut bytes = std::fs::read(&prev).unwrap();
        bytes[50] ^= 1;
        std::fs::write(&prev, &bytes).unwrap();
        assert!(load_checkpoint(&path, &aside, &o, "u").unwrap().is_none());
        assert_eq!(std::fs::read(&first).unwrap(), first_bytes, "the first one set aside was overwritten");
        assert_eq!(std::fs::read(aside.join("checkpoint.corrupt.2")).unwrap(), bytes);
    }

    #[test]
    fn a_job_dir_is_bound_to_its_job() {
        let dir = tempfile::tempdir().unwrap();
        let job = dir.path().join("jobs").join("job-000001");
        bind_job_dir(&job, &owner("job-000001")).unwrap();
        bind_job_dir(&job, &owner("job-000001")).unwrap();
        let other = Owner { job_id: "job-000001".into(), spec_digest: "d2".into() };
        let e = bind_job_dir(&job, &other).unwrap_err();
        assert!(matches!(e, JobFileError::Foreign { .. }));
        assert!(e.to_string().contains(IDENTITY_FILE), "{e}");
        assert_eq!(unknown_job_dirs(dir.path(), |_| false).unwrap(), vec![job.clone()]);
        assert!(unknown_job_dirs(dir.path(), |id| id == "job-000001").unwrap().is_empty());
    }
}
