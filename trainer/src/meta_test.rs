//! Meta-test (Table 1, Figure 2): from a trained skill, `meta_test_updates` policy-gradient
//! updates at `meta_test_lr` on a test configuration, each on fresh episodes, then
//! `meta_test_eval_episodes` evaluation episodes (`metahrl_learner::meta_test`). The same rule
//! fine-tunes the skills before the maze (`master.rs`).

use std::path::Path;

use metahrl_core::SkillDirection;
use metahrl_core::config::TestConfig;
use metahrl_core::task::{PolicyBundle, RolloutLength};
use metahrl_job::{Budget, Context, Init, JobSpec, MetaTest, MetaTestOutcome, Progress, TrainError};
use metahrl_learner::{MetaTestConfig, meta_test_or_stop};

use crate::ant_trainer::{AntSampler, AntTrainer, file, learner, skill_kind};
use crate::policy_file;
use crate::sampler::{AntEnv, LocalSampler};

/// The job's meta-test settings with the sizes its budget decides.
pub(crate) fn meta_test_config(hyper: &MetaTestConfig, b: &Budget, seed: u64, eval_episodes: u32) -> MetaTestConfig {
    MetaTestConfig {
        seed,
        updates: b.meta_test_updates as usize,
        lr: b.meta_test_lr,
        length: RolloutLength::Episodes(b.meta_test_episodes_per_update),
        eval_length: RolloutLength::Episodes(eval_episodes.max(1)),
        ..hyper.clone()
    }
}

impl<S: AntSampler> AntTrainer<S> {
    pub(crate) fn run_meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        self.meta_test_keeping_policy(job, ctx).map(|(outcome, _)| outcome)
    }

    /// [`AntTrainer::run_meta_test`], also returning the fine-tuned policy.
    fn meta_test_keeping_policy(
        &self,
        job: &MetaTest,
        ctx: &mut dyn Context,
    ) -> Result<(MetaTestOutcome, PolicyBundle), TrainError> {
        let b = &job.budget;
        let init = policy_file::load(&job.initial).map_err(file)?;
        let env = AntEnv {
            config: job.preset.config(),
            kind: skill_kind(job.skill, job.reward),
            max_episode_steps: b.episode_length,
        };
        let cfg = meta_test_config(&job.hyper.meta_test, b, job.seed, b.meta_test_eval_episodes);
        let mut counting = self.sampler();
        // Meta-test reports once, at its end: a cancel is seen before each of its updates.
        let stop = || ctx.stop_requested();
        let report = meta_test_or_stop(&mut counting, &env, &init, &cfg, &stop).map_err(learner)?;
        let (eval_mean, eval_std) = metahrl_learner::mean_std(&report.final_episode_returns);
        let mut metrics: Vec<(String, f64)> =
            report.returns.iter().enumerate().map(|(u, &r)| (format!("charts/reward_after_update_{u}"), r)).collect();
        metrics.push(("eval/mean_reward".into(), eval_mean));
        metrics.push(("eval/std_reward".into(), eval_std));
        let pool = counting.pool_stats();
        ctx.report(Progress { iteration: report.returns.len() as u64, env_steps: counting.env_steps, metrics, pool })?;
        let outcome = MetaTestOutcome {
            reward_after_update: report.returns,
            eval_mean,
            eval_std,
            eval_episodes: report.final_episode_returns.len() as u32,
        };
        Ok((outcome, report.policy))
    }
}

/// Accepts every report and keeps no checkpoint: a meta-test that runs once, for a person.
struct Detached;

impl Context for Detached {
    fn report(&mut self, _: Progress) -> Result<(), TrainError> {
        Ok(())
    }
    fn stop_requested(&self) -> bool {
        false
    }
    fn save_checkpoint(&mut self, _: u64, _: &[u8]) -> Result<(), TrainError> {
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError> {
        Ok(None)
    }
}

/// `metahrl meta-test`: one skill policy meta-tested on `preset` (a paper's preset or the
/// user's own configuration) exactly as the pipeline's meta-test unit does it, with `spec`'s
/// budget, reward and hyperparameters, on `threads` rollout threads in this process. Returns the
/// outcome and the fine-tuned policy (so that a person can watch how it walks).
pub fn meta_test_once(
    spec: &JobSpec,
    policy: &Path,
    skill: SkillDirection,
    preset: TestConfig,
    seed: u64,
    threads: usize,
) -> Result<(MetaTestOutcome, PolicyBundle), TrainError> {
    // Meta-test keeps no checkpoint, so the trainer's scratch directory is never created.
    let trainer = AntTrainer::new(LocalSampler::new(threads.max(1)), std::env::temp_dir().join("metahrl"));
    let job = MetaTest {
        skill,
        // Only the file matters to the trainer; the name is for reports.
        init: Init::Pretrained,
        preset,
        seed,
        reward: spec.skill_reward,
        budget: spec.budget,
        hyper: spec.hyperparameters.clone(),
        initial: policy.to_path_buf(),
    };
    trainer.meta_test_keeping_policy(&job, &mut Detached)
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_learner::InnerRule;

    /// The adaptation study's axes reach the meta-test from a job file: episodes per update
    /// (the budget's) and the update rule (the hyperparameters'), here from the pilot's files.
    #[test]
    fn a_job_file_sets_the_meta_tests_sample_size_and_rule() {
        let files = [
            (2, include_str!("../../docs/experiments/adaptation/pilot-adapt-kl-k2.json")),
            (10, include_str!("../../docs/experiments/adaptation/pilot-adapt-kl-k10.json")),
            (20, include_str!("../../docs/experiments/adaptation/pilot-adapt-kl-k20.json")),
        ];
        for (k, text) in files {
            let spec = JobSpec::from_json(text).expect("a valid job");
            let cfg = meta_test_config(&spec.hyperparameters.meta_test, &spec.budget, 5, 50);
            assert_eq!(cfg.length, RolloutLength::Episodes(k));
            assert_eq!(cfg.inner_rule, InnerRule::KlNormalized { kl_target: 0.01, max_lr: 10.0 });
            cfg.validate().expect("valid");
        }
    }
}
