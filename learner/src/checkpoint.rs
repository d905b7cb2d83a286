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

use std::collections::HashMap;
use std::path::Path;

use metahrl_core::policy::{Head, MlpShape, RunningMeanStd};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};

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

    fn write(&self, path: &Path) -> Result<()> {
        let views = self
            .entries
            .iter()
            .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b).map_err(ck)?)))
            .collect::<Result<Vec<_>>>()?;
        let bytes = safetensors::serialize(views, None).map_err(ck)?;
        write_atomic(path, &bytes)
    }
}

fn ck(e: impl std::fmt::Display) -> LearnerError {
    LearnerError::Checkpoint(e.to_string())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io { path: path.display().to_string(), source }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Tensors read back.
struct Loaded {
    tensors: HashMap<String, (Dtype, Vec<usize>, Vec<u8>)>,
}

impl Loaded {
    fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        let st = SafeTensors::deserialize(&bytes).map_err(ck)?;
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
        w.write(&dir.join("weights.safetensors"))?;
        let mut o = TensorSet::default();
        o.add("adam.policy.m", vec![self.policy.len()], &self.adam_policy.m);
        o.add("adam.policy.v", vec![self.policy.len()], &self.adam_policy.v);
        o.add("adam.critic.m", vec![self.critic.len()], &self.adam_critic.m);
        o.add("adam.critic.v", vec![self.critic.len()], &self.adam_critic.v);
        o.write(&dir.join("optimizer.safetensors"))?;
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
        let w = Loaded::read(&dir.join("weights.safetensors"))?;
        ppo.policy = get_policy(&w, &ppo.spec)?;
        ppo.critic = w.get_mlp("critic", &ppo.critic_shape)?;
        ppo.obs_rms = w.get_rms("obs_rms", st.obs_dim)?;
        ppo.ret_rms = w.get_rms("ret_rms", 1)?;
        let o = Loaded::read(&dir.join("optimizer.safetensors"))?;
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
}

impl<T: Scalar> Maml<T> {
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut w = TensorSet::default();
        add_policy(&mut w, &self.spec, &self.psi);
        w.add_rms("obs_rms", &self.obs_rms);
        w.write(&dir.join("weights.safetensors"))?;
        let mut o = TensorSet::default();
        o.add("adam.policy.m", vec![self.psi.len()], &self.adam.m);
        o.add("adam.policy.v", vec![self.psi.len()], &self.adam.v);
        o.write(&dir.join("optimizer.safetensors"))?;
        write_json(
            &dir.join("state.json"),
            &MamlState {
                algorithm: "maml".into(),
                config: self.cfg.clone(),
                obs_dim: self.spec.obs_dim(),
                head: self.spec.head,
                iteration: self.iteration,
                adam_step: self.adam.step,
            },
        )
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let st: MamlState = read_json(&dir.join("state.json"))?;
        if st.algorithm != "maml" {
            return Err(ck(format!("state.json holds a {} checkpoint, not maml", st.algorithm)));
        }
        let mut m = Maml::<T>::new(st.config, st.obs_dim, st.head)?;
        let w = Loaded::read(&dir.join("weights.safetensors"))?;
        m.psi = get_policy(&w, &m.spec)?;
        m.obs_rms = w.get_rms("obs_rms", st.obs_dim)?;
        let o = Loaded::read(&dir.join("optimizer.safetensors"))?;
        let n = m.psi.len();
        m.adam = Adam { step: st.adam_step, m: o.get("adam.policy.m", n)?, v: o.get("adam.policy.v", n)? };
        m.iteration = st.iteration;
        Ok(m)
    }
}
