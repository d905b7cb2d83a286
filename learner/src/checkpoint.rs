//! Checkpoints: a directory with
//! - `weights.safetensors`: per layer `{net}.layers.{i}.weight` (out x in) and `.bias`, the
//!   Gaussian `policy.log_std`, and the normalisers `obs_rms.{mean,var,count}` and (PPO)
//!   `ret_rms.*`, the reward scaling's return statistics (f64): loadable
//!   with Python's `safetensors.numpy.load_file`;
//! - `optimizer.safetensors`: Adam moments `adam.{net}.{m,v}` (flat, the compute type);
//! - `state.json`: algorithm, config, dimensions, iteration and Adam step counts.
//!
//! Every float is stored in binary, so a loaded learner continues bit-identically (the RNG
//! streams are derived from the seed and the iteration, which `state.json` holds). Files are
//! written to a temporary name and renamed, so a crash never leaves a torn checkpoint.
//!
//! Integrity: `state.json` (written last) holds the SHA-256 of both safetensors files
//! (`files_sha256`), checked on load; a mismatch is an error naming the file, so a flipped bit
//! in a weight never resumes silently. A checkpoint without digests (written before they
//! existed) is refused (`missing field files_sha256`): checkpoints are a unit's transient resume
//! point, so refusing costs at most a restarted unit, while trusting one could cost a result.

use std::collections::HashMap;
use std::path::Path;

use metahrl_core::policy::{Head, MlpShape, RunningMeanStd};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{LearnerError, Result};
use crate::maml::{Maml, MamlConfig};
use crate::nn::PolicySpec;
use crate::optim::Adam;
use crate::ppo::{Ppo, PpoConfig};
use crate::scalar::Scalar;

/// Named tensors to write.
#[derive(Default)]
struct TensorSet {
    entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
}

impl TensorSet {
    fn add<T: Scalar>(&mut self, name: impl Into<String>, shape: Vec<usize>, data: &[T]) {
        self.entries.push((name.into(), T::DTYPE, shape, T::to_le_bytes_vec(data)));
    }

    fn add_mlp<T: Scalar>(&mut self, prefix: &str, shape: &MlpShape, params: &[T]) {
        for (i, l) in shape.layers().enumerate() {
            self.add(
                format!("{prefix}.layers.{i}.weight"),
                vec![l.n_out, l.n_in],
                &params[l.w..l.w + l.n_in * l.n_out],
            );
            self.add(format!("{prefix}.layers.{i}.bias"), vec![l.n_out], &params[l.b..l.b + l.n_out]);
        }
    }

    fn add_rms(&mut self, name: &str, rms: &RunningMeanStd) {
        self.add(format!("{name}.mean"), vec![rms.mean.len()], &rms.mean);
        self.add(format!("{name}.var"), vec![rms.var.len()], &rms.var);
        self.add(format!("{name}.count"), vec![1], &[rms.count]);
    }

    /// Writes the file; returns its SHA-256 (hex), for `state.json`.
    fn write(&self, path: &Path) -> Result<String> {
        let views = self
            .entries
            .iter()
            .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b).map_err(ck)?)))
            .collect::<Result<Vec<_>>>()?;
        let bytes = safetensors::serialize(views, None).map_err(ck)?;
        write_atomic(path, &bytes)?;
        Ok(sha256_hex(&bytes))
    }
}

fn ck(e: impl std::fmt::Display) -> LearnerError {
    LearnerError::Checkpoint(e.to_string())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io { path: path.display().to_string(), source }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    metahrl_core::fs::write_atomic(path, bytes).map_err(io(path))
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of the checkpoint's safetensors files, in `state.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDigests {
    weights: String,
    optimizer: String,
}

/// Tensors read back.
struct Loaded {
    tensors: HashMap<String, (Dtype, Vec<usize>, Vec<u8>)>,
}

impl Loaded {
    /// Reads `path` and checks it against the digest `state.json` recorded for it.
    fn read(path: &Path, sha256: &str) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        let actual = sha256_hex(&bytes);
        if actual != sha256 {
            return Err(ck(format!(
                "{}: SHA-256 mismatch (state.json records {sha256}, the file has {actual}): the checkpoint is damaged",
                path.display()
            )));
        }
        let st = SafeTensors::deserialize(&bytes).map_err(|e| ck(format!("{}: {e}", path.display())))?;
        let tensors =
            st.tensors().into_iter().map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec()))).collect();
        Ok(Loaded { tensors })
    }

    fn get<T: Scalar>(&self, name: &str, len: usize) -> Result<Vec<T>> {
        let (dtype, _, data) = self.tensors.get(name).ok_or_else(|| ck(format!("tensor {name} is missing")))?;
        if *dtype != T::DTYPE {
            return Err(ck(format!("tensor {name} is {dtype:?}, expected {:?}", T::DTYPE)));
        }
        let v = T::from_le_bytes_slice(data);
        if v.len() != len {
            return Err(ck(format!("tensor {name} has {} values, expected {len}", v.len())));
        }
        Ok(v)
    }

    fn get_mlp<T: Scalar>(&self, prefix: &str, shape: &MlpShape) -> Result<Vec<T>> {
        let mut out = Vec::with_capacity(shape.n_params());
        for (i, l) in shape.layers().enumerate() {
            out.extend(self.get::<T>(&format!("{prefix}.layers.{i}.weight"), l.n_in * l.n_out)?);
            out.extend(self.get::<T>(&format!("{prefix}.layers.{i}.bias"), l.n_out)?);
        }
        Ok(out)
    }

    fn get_rms(&self, name: &str, dim: usize) -> Result<RunningMeanStd> {
        Ok(RunningMeanStd {
            mean: self.get(&format!("{name}.mean"), dim)?,
            var: self.get(&format!("{name}.var"), dim)?,
            count: self.get::<f64>(&format!("{name}.count"), 1)?[0],
        })
    }
}

fn add_policy<T: Scalar>(set: &mut TensorSet, spec: &PolicySpec, params: &[T]) {
    let n = spec.shape.n_params();
    set.add_mlp("policy", &spec.shape, &params[..n]);
    if let Head::Gaussian { act_dim } = spec.head {
        set.add("policy.log_std", vec![act_dim], &params[n..]);
    }
}

fn get_policy<T: Scalar>(l: &Loaded, spec: &PolicySpec) -> Result<Vec<T>> {
    let mut p = l.get_mlp("policy", &spec.shape)?;
    if let Head::Gaussian { act_dim } = spec.head {
        p.extend(l.get::<T>("policy.log_std", act_dim)?);
    }
    Ok(p)
}

fn write_json<S: Serialize>(path: &Path, state: &S) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(state).map_err(ck)?;
    write_atomic(path, &bytes)
}

fn read_json<S: for<'de> Deserialize<'de>>(path: &Path) -> Result<S> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    serde_json::from_slice(&bytes).map_err(|e| ck(format!("{}: {e}", path.display())))
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PpoState {
    algorithm: String,
    config: PpoConfig,
    obs_dim: usize,
    head: Head,
    iteration: u64,
    adam_policy_step: u64,
    adam_critic_step: u64,
    files_sha256: FileDigests,
}

impl<T: Scalar> Ppo<T> {
    /// Writes the checkpoint directory (created if needed).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut w = TensorSet::default();
        add_policy(&mut w, &self.spec, &self.policy);
        w.add_mlp("critic", &self.critic_shape, &self.critic);
        w.add_rms("obs_rms", &self.obs_rms);
        w.add_rms("ret_rms", &self.ret_rms);
        let weights = w.write(&dir.join("weights.safetensors"))?;
        let mut o = TensorSet::default();
        o.add("adam.policy.m", vec![self.policy.len()], &self.adam_policy.m);
        o.add("adam.policy.v", vec![self.policy.len()], &self.adam_policy.v);
        o.add("adam.critic.m", vec![self.critic.len()], &self.adam_critic.m);
        o.add("adam.critic.v", vec![self.critic.len()], &self.adam_critic.v);
        let optimizer = o.write(&dir.join("optimizer.safetensors"))?;
        write_json(
            &dir.join("state.json"),
            &PpoState {
                algorithm: "ppo".into(),
                config: self.cfg.clone(),
                obs_dim: self.spec.obs_dim(),
                head: self.spec.head,
                iteration: self.iteration,
                adam_policy_step: self.adam_policy.step,
                adam_critic_step: self.adam_critic.step,
                files_sha256: FileDigests { weights, optimizer },
            },
        )
    }

    /// Restores a learner saved by [`Ppo::save`].
    pub fn load(dir: &Path) -> Result<Self> {
        let st: PpoState = read_json(&dir.join("state.json"))?;
        if st.algorithm != "ppo" {
            return Err(ck(format!("state.json holds a {} checkpoint, not ppo", st.algorithm)));
        }
        let mut ppo = Ppo::<T>::new(st.config, st.obs_dim, st.head)?;
        let w = Loaded::read(&dir.join("weights.safetensors"), &st.files_sha256.weights)?;
        ppo.policy = get_policy(&w, &ppo.spec)?;
        ppo.critic = w.get_mlp("critic", &ppo.critic_shape)?;
        ppo.obs_rms = w.get_rms("obs_rms", st.obs_dim)?;
        ppo.ret_rms = w.get_rms("ret_rms", 1)?;
        let o = Loaded::read(&dir.join("optimizer.safetensors"), &st.files_sha256.optimizer)?;
        let (np, nc) = (ppo.policy.len(), ppo.critic.len());
        ppo.adam_policy =
            Adam { step: st.adam_policy_step, m: o.get("adam.policy.m", np)?, v: o.get("adam.policy.v", np)? };
        ppo.adam_critic =
            Adam { step: st.adam_critic_step, m: o.get("adam.critic.m", nc)?, v: o.get("adam.critic.v", nc)? };
        ppo.iteration = st.iteration;
        Ok(ppo)
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MamlState {
    algorithm: String,
    config: MamlConfig,
    obs_dim: usize,
    head: Head,
    iteration: u64,
    adam_step: u64,
    /// Meta-SGD's Adam step over the inner rates; absent under the other rules, so their
    /// checkpoints read as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    adam_lrs_step: Option<u64>,
    files_sha256: FileDigests,
}

impl<T: Scalar> Maml<T> {
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut w = TensorSet::default();
        add_policy(&mut w, &self.spec, &self.psi);
        w.add_rms("obs_rms", &self.obs_rms);
        let meta_sgd = !self.inner_lrs.is_empty();
        if meta_sgd {
            w.add("meta_sgd.inner_lrs", vec![self.inner_lrs.len()], &self.inner_lrs);
        }
        let weights = w.write(&dir.join("weights.safetensors"))?;
        let mut o = TensorSet::default();
        o.add("adam.policy.m", vec![self.psi.len()], &self.adam.m);
        o.add("adam.policy.v", vec![self.psi.len()], &self.adam.v);
        if meta_sgd {
            o.add("adam.inner_lrs.m", vec![self.inner_lrs.len()], &self.adam_lrs.m);
            o.add("adam.inner_lrs.v", vec![self.inner_lrs.len()], &self.adam_lrs.v);
        }
        let optimizer = o.write(&dir.join("optimizer.safetensors"))?;
        write_json(
            &dir.join("state.json"),
            &MamlState {
                algorithm: "maml".into(),
                config: self.cfg.clone(),
                obs_dim: self.spec.obs_dim(),
                head: self.spec.head,
                iteration: self.iteration,
                adam_step: self.adam.step,
                adam_lrs_step: meta_sgd.then_some(self.adam_lrs.step),
                files_sha256: FileDigests { weights, optimizer },
            },
        )
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let st: MamlState = read_json(&dir.join("state.json"))?;
        if st.algorithm != "maml" {
            return Err(ck(format!("state.json holds a {} checkpoint, not maml", st.algorithm)));
        }
        let mut m = Maml::<T>::new(st.config, st.obs_dim, st.head)?;
        let w = Loaded::read(&dir.join("weights.safetensors"), &st.files_sha256.weights)?;
        m.psi = get_policy(&w, &m.spec)?;
        m.obs_rms = w.get_rms("obs_rms", st.obs_dim)?;
        let o = Loaded::read(&dir.join("optimizer.safetensors"), &st.files_sha256.optimizer)?;
        let n = m.psi.len();
        m.adam = Adam { step: st.adam_step, m: o.get("adam.policy.m", n)?, v: o.get("adam.policy.v", n)? };
        // Maml::new sized the rates by the rule: Meta-SGD's must all be there.
        let k = m.inner_lrs.len();
        if k > 0 {
            m.inner_lrs = w.get("meta_sgd.inner_lrs", k)?;
            let step = st.adam_lrs_step.ok_or_else(|| ck("state.json: a Meta-SGD checkpoint without adam_lrs_step"))?;
            m.adam_lrs = Adam { step, m: o.get("adam.inner_lrs.m", k)?, v: o.get("adam.inner_lrs.v", k)? };
        }
        m.iteration = st.iteration;
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("metahrl-ckpt-integrity-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// One flipped bit in a checkpoint's weights once resumed silently: a damaged checkpoint
    /// must stop the resume, not poison the job.
    #[test]
    fn a_flipped_bit_in_either_file_fails_the_load_naming_it() {
        let ppo =
            Ppo::<f32>::new(PpoConfig { hidden: vec![4], ..PpoConfig::default() }, 3, Head::Gaussian { act_dim: 2 })
                .unwrap();
        let maml =
            Maml::<f32>::new(MamlConfig { hidden: vec![4], ..MamlConfig::default() }, 3, Head::Gaussian { act_dim: 2 })
                .unwrap();
        for (algo, file) in [("ppo", "weights"), ("ppo", "optimizer"), ("maml", "weights"), ("maml", "optimizer")] {
            let dir = tmp(&format!("{algo}-{file}"));
            let load =
                |d: &Path| if algo == "ppo" { Ppo::<f32>::load(d).map(drop) } else { Maml::<f32>::load(d).map(drop) };
            if algo == "ppo" {
                ppo.save(&dir).unwrap()
            } else {
                maml.save(&dir).unwrap()
            }
            load(&dir).unwrap();
            let path = dir.join(format!("{file}.safetensors"));
            let mut bytes = std::fs::read(&path).unwrap();
            let n = bytes.len();
            bytes[n - 3] ^= 0x04;
            std::fs::write(&path, bytes).unwrap();
            let e = load(&dir).unwrap_err().to_string();
            assert!(e.contains(&path.display().to_string()) && e.contains("SHA-256"), "{e}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn a_checkpoint_without_digests_is_refused() {
        let ppo = Ppo::<f32>::new(PpoConfig { hidden: vec![4], ..PpoConfig::default() }, 3, Head::Categorical { n: 3 })
            .unwrap();
        let dir = tmp("old");
        ppo.save(&dir).unwrap();
        let state = dir.join("state.json");
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&state).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("files_sha256");
        std::fs::write(&state, serde_json::to_vec(&v).unwrap()).unwrap();
        let e = Ppo::<f32>::load(&dir).map(drop).unwrap_err().to_string();
        assert!(e.contains("files_sha256") && e.contains("state.json"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
