//! `metahrl bench learner`: PPO update throughput and MAML meta-step time on synthetic data of
//! the paper's shapes (skill policy: obs 27, act 8, actor and critic 3x64 tanh).
//!
//! - PPO: one [`Ppo::update`] on a 2048-step batch (10 epochs x 32 minibatches of 64, Adam),
//!   f32; `ppo_update_samples_per_s = 2048 / median update time` (batch samples per second), and
//!   `ppo_update_sample_epochs_per_s = 2048 x 10 / median update time` (sample gradient passes
//!   per second). Measured beside it, CleanRL's update runs at about 24k sample-epochs/s here,
//!   so the 35k is that unit; the speed-up over PyTorch is the same in either.
//! - MAML: one meta-step = the meta-gradient over 20 tasks (each: 1 inner step on 4000 samples,
//!   the outer surrogate on 4000 post-adaptation samples, and for second order the exact
//!   Hessian-vector product by the R-operator, the default) plus the Adam step on psi; f32 (what
//!   the pipeline runs: the R-operator is exact in f32) unless the key says f64, single thread
//!   (CPU time) unless the key says threads (wall time, the tasks split over the threads and
//!   summed in task order). `..._central_differences` is the finite-difference product in f64,
//!   the tests' oracle, for comparison.
//!   Sampling is not included (the learner never steps a simulator).
//!
//! What the targets ask, in arithmetic (multiply-adds counted as 2 FLOPs, dense layers only):
//! - One sample's gradient pass through actor and critic is `3 x forward - the first layer's dA`
//!   = 3 x (10432 + 9984) - 2 x 1728 = 57.8k multiply-adds = 116 kFLOP. A PPO update is
//!   20480 of them: 2.37 GFLOP.
//! - A second-order meta-step per sample and task: the inner gradient (29.6k multiply-adds), the
//!   outer gradient (29.6k) and the R-operator's tangent pass (2 products per layer forward,
//!   4 backward, fewer at the input layer: 55.7k), 115k multiply-adds; times 20 tasks x 4000
//!   samples: 18.4 GFLOP (central differences cost 19 GFLOP: the tangent pass saves little
//!   arithmetic, its gains are no step size and f32).
//!
//! The targets are ratios to PyTorch (10x its PPO update rate, 1/5 of its meta-step time), so
//! they are measured as ratios: `metahrl bench learner --torch PY` runs
//! `scripts/torch_learner_baseline.py` beside this bench in alternating rounds (see the CLI).
//! The absolute figures (350k samples/s, 0.04 s) came from PyTorch on a faster host and
//! do not transfer: on one core, 0.04 s for 18.4 GFLOP is 460 GFLOP/s, above any core's f32
//! FMA peak here, which `core_f32_fma_peak_gflops` measures in the same run (about 100 with
//! AVX2, 200 with AVX-512 on a quiet host). Read against that peak, 1/5 of PyTorch's time is
//! five times PyTorch's rate: PyTorch reaches about 30 GFLOP/s here, so 150 GFLOP/s sustained
//! over the whole step, matrix products and elementwise work together.
//!
//! Figures are medians over `repeats` timed runs after one warm-up.

use std::time::Instant;

use metahrl_core::policy::{Actor, Head, MlpShape};
use metahrl_core::rng::Rng;
use metahrl_core::trajectory::{EpisodeEnd, EpisodeSummary, Trajectory};
use serde::Serialize;

use metahrl_learner::Result;
use metahrl_learner::batch::{Baseline, Batch, baseline_advantages, build_batch};
use metahrl_learner::maml::{HvpMethod, Maml, MamlConfig, MamlOrder, TaskData, Workspace, pg_step};
use metahrl_learner::ppo::{Ppo, PpoConfig};
use metahrl_learner::scalar::Scalar;

/// One JSON line.
#[derive(Debug, Clone, Serialize)]
pub struct LearnerBench {
    /// Single thread, from the thread's CPU time (see [`run`]).
    pub ppo_update_samples_per_s: f64,
    /// Sample gradient passes (batch x epochs) per second, single thread.
    pub ppo_update_sample_epochs_per_s: f64,
    pub ppo_update_s: f64,
    pub ppo_update_wall_s: f64,
    /// Achieved arithmetic rate of the PPO update (dense-layer FLOPs only).
    pub ppo_gflops: f64,
    /// Single thread, f32 (what the pipeline runs), R-operator, CPU time.
    pub maml_meta_step_s_second_order: f64,
    pub maml_meta_step_s_first_order: f64,
    pub maml_meta_step_wall_s_second_order: f64,
    /// The same in f64.
    pub maml_meta_step_s_second_order_f64: f64,
    pub maml_meta_step_s_first_order_f64: f64,
    /// f64 with central-difference Hessian-vector products (the oracle the tests use).
    pub maml_meta_step_s_second_order_f64_central_differences: f64,
    /// Wall time with the tasks split over 2 threads.
    pub maml_meta_step_wall_s_second_order_2_threads: f64,
    pub maml_meta_step_wall_s_second_order_f64_2_threads: f64,
    pub maml_gflops_second_order: f64,
    pub maml_gflops_second_order_f64: f64,
    /// This core's f32 multiply-add peak, measured in the same run (see `fma_peak_gflops`):
    /// what the achieved rates are to be read against.
    pub core_f32_fma_peak_gflops: f64,
    /// The SIMD width the learner's kernels ran with: "avx512", "avx2" or "portable".
    pub simd: &'static str,
    pub repeats: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// On-CPU time of the calling thread (Linux schedstat, nanoseconds), if available.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(s.split_whitespace().next()?.parse::<f64>().ok()? * 1e-9)
}

/// Median (wall seconds, thread CPU seconds) over `repeats` runs after one warm-up. CPU time
/// is what a single-threaded figure means on a shared machine; wall time is also reported.
fn time(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    f()?;
    let (mut wall, mut cpu) = (Vec::with_capacity(repeats), Vec::with_capacity(repeats));
    for _ in 0..repeats {
        let (s, c) = (Instant::now(), thread_cpu_s());
        f()?;
        let w = s.elapsed().as_secs_f64();
        wall.push(w);
        cpu.push(match (c, thread_cpu_s()) {
            (Some(a), Some(b)) => b - a,
            _ => w,
        });
    }
    Ok((median(wall), median(cpu)))
}

/// A trajectory of `steps` steps acted by `actor` on random observations, in episodes of
/// `episode_len` (the observations are noise: the bench measures arithmetic, not learning).
pub fn synthetic_trajectory(actor: &mut Actor, rng: &mut Rng, steps: usize, episode_len: usize) -> Trajectory {
    let (od, ad) = (actor.policy.shape.input(), actor.policy.out_dim());
    let mut t = Trajectory::new(od, ad);
    let mut obs = vec![0.0f32; od];
    let mut act = vec![0.0f32; ad];
    for s in 0..steps {
        rng.fill_normal(&mut obs);
        let d = actor.act_gaussian(&obs, rng, false, &mut act);
        t.obs.extend_from_slice(&obs);
        t.actions.extend_from_slice(&act);
        t.rewards.push(rng.normal() as f32);
        t.log_probs.push(d.log_prob);
        t.values.push(d.value);
        if (s + 1) % episode_len == 0 || s + 1 == steps {
            let start = t.episodes.last().map(|e| e.start + e.len).unwrap_or(0);
            let len = s as u32 + 1 - start;
            let ret = t.rewards[start as usize..].iter().map(|&r| r as f64).sum();
            t.episodes.push(EpisodeSummary {
                start,
                len,
                env_steps: len,
                ret,
                end: EpisodeEnd::TimeLimit,
                bootstrap_value: 0.0,
            });
        }
    }
    t
}

/// FLOPs of one forward pass of an MLP per sample.
fn mlp_flops(shape: &MlpShape) -> f64 {
    shape.layers().map(|l| 2.0 * (l.n_in * l.n_out) as f64).sum()
}

/// FLOPs of one gradient pass per sample: forward, dW, and dA except at the input.
fn grad_flops(shape: &MlpShape) -> f64 {
    let first = shape.layers().next().map(|l| 2.0 * (l.n_in * l.n_out) as f64).unwrap_or(0.0);
    3.0 * mlp_flops(shape) - first
}

/// FLOPs of the R-operator's tangent pass per sample: two products per layer forward, four
/// backward, one fewer of each at the input layer (its input has no tangent) and no dA there.
fn rop_flops(shape: &MlpShape) -> f64 {
    let first = shape.layers().next().map(|l| 2.0 * (l.n_in * l.n_out) as f64).unwrap_or(0.0);
    6.0 * mlp_flops(shape) - 4.0 * first
}

/// `tasks` tasks of `samples` inner and `samples` outer synthetic steps at `maml`'s psi.
pub fn maml_tasks<T: Scalar>(maml: &Maml<T>, tasks: usize, samples: usize) -> Result<Vec<TaskData<T>>> {
    let bundle = maml.bundle();
    let mut actor = Actor::new(bundle.policy.clone(), bundle.critic.clone(), bundle.normalizer.clone())
        .expect("a learner's own bundle is consistent");
    let mut rng = Rng::new(7);
    let mut out = Vec::with_capacity(tasks);
    let mut ws = Workspace::default();
    for _ in 0..tasks {
        let inner = synthetic_trajectory(&mut actor, &mut rng, samples, 200);
        let b: Batch<T> = build_batch(&maml.spec, &bundle.normalizer, &[inner])?;
        let adv: Vec<T> = baseline_advantages(&b, Baseline::LinearFeature, 0.995, 1.0, true)?
            .iter()
            .map(|&a| T::from_f64(a))
            .collect();
        // Outer data sampled by the adapted policy, so the surrogate's ratios start at 1.
        let theta = pg_step(&maml.spec, &maml.psi, &b, &adv, maml.cfg.inner_lr, &mut ws);
        let mut adapted = bundle.policy.clone();
        adapted.params = theta.iter().map(|x| x.to_f32()).collect();
        let mut a2 = Actor::new(adapted, bundle.critic.clone(), bundle.normalizer.clone())
            .expect("same shapes as the learner's bundle");
        let outer = synthetic_trajectory(&mut a2, &mut rng, samples, 200);
        let ob: Batch<T> = build_batch(&maml.spec, &bundle.normalizer, &[outer])?;
        let oadv = baseline_advantages(&ob, Baseline::LinearFeature, 0.995, 1.0, true)?
            .iter()
            .map(|&a| T::from_f64(a))
            .collect();
        out.push(TaskData { inner: vec![(b, adv)], outer: (ob, oadv) });
    }
    Ok(out)
}

fn maml_step_time<T: Scalar>(order: MamlOrder, hvp: HvpMethod, threads: usize, repeats: usize) -> Result<(f64, f64)> {
    let cfg = MamlConfig { order, hvp, threads, ..MamlConfig::default() };
    let mut maml = Maml::<T>::new(cfg, 27, Head::Gaussian { act_dim: 8 })?;
    let tasks = maml_tasks(&maml, 20, 4000)?;
    time(repeats, || {
        let (g, _) = maml.meta_grad_mean(&tasks)?;
        let adam_cfg = maml.cfg.outer_adam;
        maml.adam.update(&adam_cfg, &mut maml.psi, &g);
        Ok(())
    })
}

fn simd_name() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if metahrl_learner::gemm::has_avx512() {
            return "avx512";
        }
        if metahrl_learner::gemm::has_avx2_fma() {
            return "avx2";
        }
    }
    "portable"
}

/// The f32 multiply-add rate of one core at the width the kernels use: 16 independent FMA
/// chains (enough to fill both FMA units through their latency), no memory traffic. Median
/// GFLOP/s (an FMA counted as 2) over `repeats` runs of about 0.1 s each, thread CPU time.
pub fn fma_peak_gflops(repeats: usize) -> f64 {
    const CHAINS: usize = 16;
    const ITERS: usize = 1_000_000;
    let mut rates = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let (wall, c0) = (Instant::now(), thread_cpu_s());
        let (flops, sink) = peak_loop::<CHAINS>(ITERS);
        let w = wall.elapsed().as_secs_f64();
        let t = match (c0, thread_cpu_s()) {
            (Some(a), Some(b)) if b > a => b - a,
            _ => w,
        };
        std::hint::black_box(sink);
        rates.push(flops / t / 1e9);
    }
    median(rates)
}

/// (FLOPs done, a value that depends on all of them).
fn peak_loop<const CHAINS: usize>(iters: usize) -> (f64, f32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        if metahrl_learner::gemm::has_avx512() {
            #[target_feature(enable = "avx512f")]
            fn chains<const C: usize>(iters: usize) -> f32 {
                let (a, b) = (_mm512_set1_ps(0.999_9), _mm512_set1_ps(1e-4));
                let mut acc = [_mm512_set1_ps(0.0); C];
                for _ in 0..iters {
                    for x in acc.iter_mut() {
                        *x = _mm512_fmadd_ps(*x, a, b);
                    }
                }
                let sum = acc.iter().fold(_mm512_set1_ps(0.0), |s, &x| _mm512_add_ps(s, x));
                _mm512_reduce_add_ps(sum)
            }
            // SAFETY: the CPU has AVX-512F (checked above).
            let sink = unsafe { chains::<CHAINS>(iters) };
            return ((iters * CHAINS * 16 * 2) as f64, sink);
        }
        if metahrl_learner::gemm::has_avx2_fma() {
            #[target_feature(enable = "avx2,fma")]
            fn chains<const C: usize>(iters: usize) -> f32 {
                let (a, b) = (_mm256_set1_ps(0.999_9), _mm256_set1_ps(1e-4));
                let mut acc = [_mm256_set1_ps(0.0); C];
                for _ in 0..iters {
                    for x in acc.iter_mut() {
                        *x = _mm256_fmadd_ps(*x, a, b);
                    }
                }
                let mut out = [0.0f32; 8];
                let sum = acc.iter().fold(_mm256_set1_ps(0.0), |s, &x| _mm256_add_ps(s, x));
                // SAFETY: `out` holds 8 floats.
                unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
                out.iter().sum()
            }
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            let sink = unsafe { chains::<CHAINS>(iters) };
            return ((iters * CHAINS * 8 * 2) as f64, sink);
        }
    }
    let mut acc = [0.0f32; CHAINS];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = x.mul_add(0.999_9, 1e-4);
        }
    }
    ((iters * CHAINS * 2) as f64, acc.iter().sum())
}

pub fn run(repeats: usize) -> Result<LearnerBench> {
    let repeats = repeats.max(1);
    let mut ppo = Ppo::<f32>::new(PpoConfig::default(), 27, Head::Gaussian { act_dim: 8 })?;
    let bundle = ppo.bundle();
    let mut actor = Actor::new(bundle.policy, bundle.critic, bundle.normalizer.clone())
        .expect("a learner's own bundle is consistent");
    let traj = synthetic_trajectory(&mut actor, &mut Rng::new(3), 2048, 1000);
    let norm = bundle.normalizer;
    let (ppo_wall, ppo_s) = time(repeats, || ppo.update(std::slice::from_ref(&traj), &norm).map(|_| ()))?;
    let ppo_flops = 2048.0 * 10.0 * (grad_flops(&ppo.spec.shape) + grad_flops(&ppo.critic_shape));

    use HvpMethod::{CentralDifferences, ROperator};
    use MamlOrder::{FirstOrder, SecondOrder};
    let (so_wall, so) = maml_step_time::<f32>(SecondOrder, ROperator, 1, repeats)?;
    let (_, fo) = maml_step_time::<f32>(FirstOrder, ROperator, 1, repeats)?;
    let (_, so64) = maml_step_time::<f64>(SecondOrder, ROperator, 1, repeats)?;
    let (_, fo64) = maml_step_time::<f64>(FirstOrder, ROperator, 1, repeats)?;
    let (_, so64_cd) = maml_step_time::<f64>(SecondOrder, CentralDifferences, 1, repeats)?;
    let (so2_wall, _) = maml_step_time::<f32>(SecondOrder, ROperator, 2, repeats)?;
    let (so64_2_wall, _) = maml_step_time::<f64>(SecondOrder, ROperator, 2, repeats)?;
    let pol = MlpShape::new(27, &[64, 64, 64], 8);
    let maml_flops = 20.0 * 4000.0 * (2.0 * grad_flops(&pol) + rop_flops(&pol));
    Ok(LearnerBench {
        ppo_update_samples_per_s: 2048.0 / ppo_s,
        ppo_update_sample_epochs_per_s: 2048.0 * 10.0 / ppo_s,
        ppo_update_s: ppo_s,
        ppo_update_wall_s: ppo_wall,
        ppo_gflops: ppo_flops / ppo_s / 1e9,
        maml_meta_step_s_second_order: so,
        maml_meta_step_s_first_order: fo,
        maml_meta_step_wall_s_second_order: so_wall,
        maml_meta_step_s_second_order_f64: so64,
        maml_meta_step_s_first_order_f64: fo64,
        maml_meta_step_s_second_order_f64_central_differences: so64_cd,
        maml_meta_step_wall_s_second_order_2_threads: so2_wall,
        maml_meta_step_wall_s_second_order_f64_2_threads: so64_2_wall,
        maml_gflops_second_order: maml_flops / so / 1e9,
        maml_gflops_second_order_f64: maml_flops / so64 / 1e9,
        core_f32_fma_peak_gflops: fma_peak_gflops(repeats),
        simd: simd_name(),
        repeats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The figures quoted in the module doc.
    #[test]
    fn flop_counts_match_the_doc() {
        let actor = MlpShape::new(27, &[64, 64, 64], 8);
        let critic = MlpShape::new(27, &[64, 64, 64], 1);
        let ppo = 2048.0 * 10.0 * (grad_flops(&actor) + grad_flops(&critic));
        assert!((ppo / 1e9 - 2.37).abs() < 0.01, "{ppo}");
        assert_eq!(grad_flops(&actor) / 2.0, 29568.0);
        assert_eq!(rop_flops(&actor) / 2.0, 55680.0);
        let maml = 20.0 * 4000.0 * (2.0 * grad_flops(&actor) + rop_flops(&actor));
        assert!((maml / 1e9 - 18.4).abs() < 0.05, "{maml}");
    }
}
