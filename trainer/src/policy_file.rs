//! Exported policies: one safetensors file per [`PolicyBundle`], readable from Python with
//! `safetensors.numpy.load_file` (tensors) and `safe_open(...).metadata()` (shapes and head).
//!
//! Tensors (f32): `policy.layers.{i}.weight` (out x in) and `.bias`, `policy.log_std` (Gaussian
//! head only), `critic.layers.{i}.*`, `obs_norm.mean`, `obs_norm.inv_std`. Metadata: `format`,
//! `head` (`gaussian` or `categorical`), `n_out`, `policy_sizes`, `critic_sizes` (layer widths,
//! comma-separated), `obs_clip`, `version`, `sha256`. The layout matches the learner's
//! checkpoints, so one Python snippet reads both.
//!
//! Integrity: `sha256` is the SHA-256 (hex) of [`content_digest`]: every tensor (name, dtype,
//! shape, bytes, in name order) and every other metadata entry (in key order). [`decode`]
//! recomputes it and refuses a file whose digest does not match (a flipped bit in a weight
//! would otherwise load silently). Files written before the digest existed (no `sha256` entry,
//! e.g. `docs/data/learn/policies/*.safetensors`) are accepted, with a warning naming the file:
//! they hold published results and cannot be re-signed retroactively without vouching for them.

use std::collections::HashMap;
use std::path::Path;

use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};
use metahrl_core::task::PolicyBundle;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use sha2::{Digest, Sha256};

const FORMAT: &str = "metahrl.policy.v1";
/// Metadata key of the content digest.
const DIGEST_KEY: &str = "sha256";

#[derive(Debug, thiserror::Error)]
pub enum PolicyFileError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {reason}")]
    Format { path: String, reason: String },
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn sizes_text(s: &MlpShape) -> String {
    s.sizes.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(",")
}

fn mlp_tensors(out: &mut Vec<(String, Vec<usize>, Vec<u8>)>, prefix: &str, shape: &MlpShape, params: &[f32]) {
    for (i, l) in shape.layers().enumerate() {
        let w = &params[l.w..l.w + l.n_in * l.n_out];
        out.push((format!("{prefix}.layers.{i}.weight"), vec![l.n_out, l.n_in], f32_bytes(w)));
        out.push((format!("{prefix}.layers.{i}.bias"), vec![l.n_out], f32_bytes(&params[l.b..l.b + l.n_out])));
    }
}

/// The file's bytes.
pub fn encode(bundle: &PolicyBundle) -> Vec<u8> {
    let mut tensors = Vec::new();
    let p = &bundle.policy;
    let n_mlp = p.shape.n_params();
    mlp_tensors(&mut tensors, "policy", &p.shape, &p.params[..n_mlp]);
    let (head, n_out) = match p.head {
        Head::Gaussian { act_dim } => {
            tensors.push(("policy.log_std".into(), vec![act_dim], f32_bytes(&p.params[n_mlp..])));
            ("gaussian", act_dim)
        }
        Head::Categorical { n } => ("categorical", n),
    };
    mlp_tensors(&mut tensors, "critic", &bundle.critic.shape, &bundle.critic.params);
    let norm = &bundle.normalizer;
    tensors.push(("obs_norm.mean".into(), vec![norm.mean.len()], f32_bytes(&norm.mean)));
    tensors.push(("obs_norm.inv_std".into(), vec![norm.inv_std.len()], f32_bytes(&norm.inv_std)));
    let mut metadata: HashMap<String, String> = [
        ("format", FORMAT.to_owned()),
        ("head", head.to_owned()),
        ("n_out", n_out.to_string()),
        ("policy_sizes", sizes_text(&p.shape)),
        ("critic_sizes", sizes_text(&bundle.critic.shape)),
        // Bit-exact through text: Rust prints the shortest string that parses back to the same f32.
        ("obs_clip", norm.clip.to_string()),
        ("version", bundle.version.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(name, shape, data)| {
            let view = TensorView::new(Dtype::F32, shape.clone(), data)
                .expect("shape and byte length come from the same slice, so they agree");
            (name.clone(), view)
        })
        .collect();
    let digest = content_digest(views.iter().map(|(n, v)| (n.as_str(), v.dtype(), v.shape(), v.data())), &metadata);
    metadata.insert(DIGEST_KEY.to_owned(), digest);
    safetensors::serialize(views, Some(metadata)).expect("serialising in-memory f32 tensors cannot fail")
}

/// SHA-256 (hex) of a file's content: every tensor (by name) and every metadata entry but the
/// digest itself (by key), each length-prefixed so that no two contents encode alike.
pub fn content_digest<'a>(
    tensors: impl Iterator<Item = (&'a str, Dtype, &'a [usize], &'a [u8])>,
    metadata: &HashMap<String, String>,
) -> String {
    let mut h = Sha256::new();
    let mut field = |bytes: &[u8]| {
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    let mut tensors: Vec<_> = tensors.collect();
    tensors.sort_by(|a, b| a.0.cmp(b.0));
    for (name, dtype, shape, data) in tensors {
        field(name.as_bytes());
        field(format!("{dtype:?}").as_bytes());
        field(&shape.iter().flat_map(|&d| (d as u64).to_le_bytes()).collect::<Vec<u8>>());
        field(data);
    }
    let mut keys: Vec<&String> = metadata.keys().filter(|k| *k != DIGEST_KEY).collect();
    keys.sort();
    for k in keys {
        field(k.as_bytes());
        field(metadata[k].as_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes the file atomically and durably ([`metahrl_core::fs::write_atomic`]).
pub fn save(path: &Path, bundle: &PolicyBundle) -> Result<(), PolicyFileError> {
    let io = |source| PolicyFileError::Io { path: path.display().to_string(), source };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    metahrl_core::fs::write_atomic(path, &encode(bundle)).map_err(io)
}

/// Reads and checks a policy file; a digest mismatch is an error naming the file, a file
/// without a digest (written before digests) loads with a warning naming it.
pub fn load(path: &Path) -> Result<PolicyBundle, PolicyFileError> {
    let bytes =
        std::fs::read(path).map_err(|source| PolicyFileError::Io { path: path.display().to_string(), source })?;
    let (bundle, integrity) = decode_checked(&bytes)
        .map_err(|reason| PolicyFileError::Format { path: path.display().to_string(), reason })?;
    if integrity == Integrity::Unverified {
        tracing::warn!(path = %path.display(), "policy file has no sha256 (written before digests); loaded unverified");
    }
    Ok(bundle)
}

/// Whether a decoded file's digest was checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Integrity {
    /// The `sha256` entry matched the content.
    Verified,
    /// The file has no `sha256` entry (written before digests).
    Unverified,
}

fn parse_sizes(meta: &HashMap<String, String>, key: &str) -> Result<MlpShape, String> {
    let text = meta.get(key).ok_or_else(|| format!("metadata {key} is missing"))?;
    let sizes = text
        .split(',')
        .map(|s| s.parse::<usize>().map_err(|e| format!("metadata {key}: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    if sizes.len() < 2 || sizes.contains(&0) {
        return Err(format!("metadata {key} = {text:?} is not a list of at least two positive widths"));
    }
    Ok(MlpShape { sizes })
}

/// Parses the file's bytes; every size is checked against the tensors, and the digest (if
/// any, see [`decode_checked`]) against the content.
pub fn decode(bytes: &[u8]) -> Result<PolicyBundle, String> {
    decode_checked(bytes).map(|(bundle, _)| bundle)
}

/// [`decode`], saying whether the file carried a digest.
pub fn decode_checked(bytes: &[u8]) -> Result<(PolicyBundle, Integrity), String> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(format!("not a {FORMAT} file (metadata format = {:?})", meta.get("format")));
    }
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let integrity = match meta.get(DIGEST_KEY) {
        None => Integrity::Unverified,
        Some(expected) => {
            let tensors = st.tensors();
            let actual =
                content_digest(tensors.iter().map(|(n, v)| (n.as_str(), v.dtype(), v.shape(), v.data())), &meta);
            if &actual != expected {
                return Err(format!(
                    "SHA-256 mismatch (metadata sha256 {expected}, content {actual}): the file is damaged"
                ));
            }
            Integrity::Verified
        }
    };
    let get = |name: &str, len: usize| -> Result<Vec<f32>, String> {
        let t = st.tensor(name).map_err(|e| format!("tensor {name}: {e}"))?;
        if t.dtype() != Dtype::F32 {
            return Err(format!("tensor {name} is {:?}, expected F32", t.dtype()));
        }
        let v: Vec<f32> =
            t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("chunks of 4 bytes"))).collect();
        if v.len() != len {
            return Err(format!("tensor {name} has {} values, expected {len}", v.len()));
        }
        Ok(v)
    };
    let get_mlp = |prefix: &str, shape: &MlpShape| -> Result<Vec<f32>, String> {
        let mut out = Vec::with_capacity(shape.n_params());
        for (i, l) in shape.layers().enumerate() {
            out.extend(get(&format!("{prefix}.layers.{i}.weight"), l.n_in * l.n_out)?);
            out.extend(get(&format!("{prefix}.layers.{i}.bias"), l.n_out)?);
        }
        Ok(out)
    };
    let policy_shape = parse_sizes(&meta, "policy_sizes")?;
    let critic_shape = parse_sizes(&meta, "critic_sizes")?;
    let n_out: usize = meta.get("n_out").and_then(|s| s.parse().ok()).ok_or("metadata n_out is missing or bad")?;
    let head = match meta.get("head").map(String::as_str) {
        Some("gaussian") => Head::Gaussian { act_dim: n_out },
        Some("categorical") => Head::Categorical { n: n_out },
        other => return Err(format!("metadata head = {other:?}, expected gaussian or categorical")),
    };
    let mut params = get_mlp("policy", &policy_shape)?;
    if let Head::Gaussian { act_dim } = head {
        params.extend(get("policy.log_std", act_dim)?);
    }
    let obs_dim = policy_shape.input();
    let clip: f32 = meta.get("obs_clip").and_then(|s| s.parse().ok()).ok_or("metadata obs_clip is missing or bad")?;
    let version: u64 = meta.get("version").and_then(|s| s.parse().ok()).ok_or("metadata version is missing or bad")?;
    let bundle = PolicyBundle {
        version,
        critic: Mlp { params: get_mlp("critic", &critic_shape)?, shape: critic_shape },
        policy: PolicyNet { shape: policy_shape, head, params },
        normalizer: ObsNormalizer {
            mean: get("obs_norm.mean", obs_dim)?,
            inv_std: get("obs_norm.inv_std", obs_dim)?,
            clip,
        },
    };
    Ok((bundle, integrity))
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_core::rng::Rng;

    fn bundle(head: Head, obs: usize) -> PolicyBundle {
        let mut rng = Rng::new(7);
        let shape = MlpShape::new(
            obs,
            &[5, 4],
            match head {
                Head::Gaussian { act_dim } => act_dim,
                Head::Categorical { n } => n,
            },
        );
        let n = PolicyNet::n_params(&shape, head);
        let critic_shape = MlpShape::new(obs, &[3], 1);
        PolicyBundle {
            version: 12,
            policy: PolicyNet { shape, head, params: (0..n).map(|_| rng.normal() as f32).collect() },
            critic: Mlp {
                params: (0..critic_shape.n_params()).map(|_| rng.normal() as f32).collect(),
                shape: critic_shape,
            },
            normalizer: ObsNormalizer {
                mean: (0..obs).map(|_| rng.normal() as f32).collect(),
                inv_std: vec![0.3; obs],
                clip: 10.0,
            },
        }
    }

    #[test]
    fn round_trips_both_heads_bit_for_bit() {
        for (head, obs) in [(Head::Gaussian { act_dim: 3 }, 6), (Head::Categorical { n: 4 }, 9)] {
            let b = bundle(head, obs);
            assert_eq!(decode(&encode(&b)).unwrap(), b);
        }
        let mut b = bundle(Head::Gaussian { act_dim: 2 }, 3);
        b.normalizer = ObsNormalizer::identity(3);
        assert_eq!(decode(&encode(&b)).unwrap(), b, "an infinite clip survives the text metadata");
    }

    /// One flipped bit in a weight once loaded silently: a damaged file must never pass for a policy.
    #[test]
    fn a_flipped_bit_fails_the_load_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("skill.safetensors");
        let b = bundle(Head::Gaussian { act_dim: 3 }, 6);
        save(&path, &b).unwrap();
        assert_eq!(load(&path).unwrap(), b);
        assert_eq!(decode_checked(&std::fs::read(&path).unwrap()).unwrap().1, Integrity::Verified);
        let clean = std::fs::read(&path).unwrap();
        // The last byte is the last tensor's data (a weight, a bias or the normaliser).
        let mut bytes = clean.clone();
        let n = bytes.len();
        bytes[n - 1] ^= 0x01;
        std::fs::write(&path, &bytes).unwrap();
        let e = load(&path).unwrap_err().to_string();
        assert!(e.contains(&path.display().to_string()) && e.contains("SHA-256"), "{e}");
        // Any single bit in the data section: an error, never another policy.
        let header = 8 + u64::from_le_bytes(clean[..8].try_into().unwrap()) as usize;
        for i in (header..n).step_by(7) {
            let mut bytes = clean.clone();
            bytes[i] ^= 0x80;
            assert!(decode(&bytes).is_err(), "byte {i}");
        }
    }

    #[test]
    fn files_without_a_digest_still_load() {
        let b = bundle(Head::Categorical { n: 4 }, 5);
        // The same file as before digests existed: re-serialised without the sha256 entry.
        let bytes = encode(&b);
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let mut meta = header.metadata().clone().unwrap();
        meta.remove(DIGEST_KEY);
        let old = safetensors::serialize(st.tensors(), Some(meta)).unwrap();
        let (back, integrity) = decode_checked(&old).unwrap();
        assert_eq!((back, integrity), (b, Integrity::Unverified));
        // The repository's published policies predate digests and must keep loading.
        let published = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/data/learn/policies");
        for name in ["plus-x", "minus-x", "plus-y", "minus-y"] {
            let path = published.join(format!("{name}.safetensors"));
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(decode_checked(&bytes).unwrap().1, Integrity::Unverified, "{}", path.display());
            load(&path).unwrap_or_else(|e| panic!("{e}"));
        }
    }

    #[test]
    fn damaged_files_are_errors() {
        let bytes = encode(&bundle(Head::Categorical { n: 4 }, 5));
        assert!(decode(&bytes[..bytes.len() / 2]).is_err());
        assert!(decode(b"not a safetensors file").is_err());
    }
}
