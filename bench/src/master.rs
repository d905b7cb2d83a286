//! `bench master`: the master of Algorithm 2 trained on a run's skills, apart from the
//! pipeline, in any maze, with its learning curve.
//!
//! For each Table 2 setting and initialisation of the run, the skills are taken as `bench maze`
//! takes them (kept, else fine-tuned here by the job's meta-test rule), frozen, and a master is
//! trained on them by PPO with the job's `hyperparameters.master_ppo`, as the pipeline's master
//! stage does. The report is the curve a master is read by: the success rate of each update's
//! episodes against env steps, approx_kl, clip fraction, the entropy of the skill choice and
//! explained variance, by tenths of the run. The masters and the skills they chose among are
//! written to a new job directory (`--out`) whose `results.json` holds the job with the maze,
//! h and episode length trained on, so that `bench maze --run OUT --arms master,...` evaluates
//! them beside the oracles on paired seeds.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use metahrl_core::SkillDirection;
use metahrl_core::maze::MazeSpec;
use metahrl_core::rng::derive_seed;
use metahrl_job::{Init, MasterFiles, master_dir_path, skill_policy_path};
use metahrl_learner::{PpoConfig, PpoMetrics};
use metahrl_trainer::{MasterRun, policy_file, train_master_once};
use serde::Serialize;

use crate::maze::{Run, SkillSource, plan, skills_for};

/// What `bench master` trains.
pub struct MasterBench {
    pub run: PathBuf,
    /// The job directory the masters are written to.
    pub out: PathBuf,
    /// The maze; `None` = the job's.
    pub maze: Option<MazeSpec>,
    /// h; `None` = the job's `budget.skill_horizon`.
    pub skill_horizon: Option<u32>,
    /// Episode limit; `None` = the job's `budget.maze_episode_length`.
    pub max_steps: Option<u32>,
    /// Master updates; `None` = the job's `budget.master_iterations`.
    pub updates: Option<u64>,
    /// Episodes per update; `None` = the job's `budget.master_episodes_per_update`.
    pub episodes_per_update: Option<u32>,
    /// The master's PPO settings (the job's, with any patch applied).
    pub ppo: PpoConfig,
    pub settings: Vec<String>,
    pub inits: Vec<Init>,
    pub raw: bool,
    pub seed: u64,
    pub threads: usize,
}

/// One update of a master's training.
#[derive(Debug, Clone, Serialize)]
pub struct MasterUpdate {
    pub update: u64,
    pub env_steps: u64,
    /// Share of the update's episodes that reached the goal (the maze pays 1 there and nothing
    /// else, so it is their mean return); `None` if no episode ended.
    pub success_rate: Option<f64>,
    pub approx_kl: f64,
    pub clip_frac: f64,
    /// Entropy of the skill choice (at most ln 4 = 1.386).
    pub entropy: f64,
    pub explained_variance: f64,
    /// Skill decisions per episode of the update (the master's steps: the episode length
    /// over h, fewer when the goal ends it).
    pub decisions_per_episode: Option<f64>,
}

/// Means over tenths of a run's updates (the last tenth takes the remainder).
fn tenths(curve: &[MasterUpdate], f: impl Fn(&MasterUpdate) -> Option<f64>) -> Vec<f64> {
    let n = curve.len();
    (0..10.min(n))
        .map(|t| {
            let (lo, hi) = (t * n / 10.min(n), (t + 1) * n / 10.min(n));
            let v: Vec<f64> = curve[lo..hi].iter().filter_map(&f).collect();
            if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
        })
        .collect()
}

/// One (setting, init) of the report.
#[derive(Debug, Serialize)]
pub struct MasterCell {
    pub skills: SkillSource,
    pub env_steps: u64,
    pub wall_s: f64,
    pub success_rate_tenths: Vec<f64>,
    pub approx_kl_tenths: Vec<f64>,
    pub clip_frac_tenths: Vec<f64>,
    pub entropy_tenths: Vec<f64>,
    pub explained_variance_tenths: Vec<f64>,
    pub curve: Vec<MasterUpdate>,
}

#[derive(Debug, Serialize)]
pub struct MasterReport {
    pub run: String,
    pub out: String,
    pub maze: String,
    pub skill_horizon: u32,
    pub max_steps: u32,
    pub updates: u64,
    pub episodes_per_update: u32,
    pub seed: u64,
    /// `{SETTING: {INIT: MasterCell}}`.
    pub settings: BTreeMap<String, BTreeMap<String, MasterCell>>,
}

fn update_row(m: &PpoMetrics, env_steps: u64) -> MasterUpdate {
    MasterUpdate {
        update: m.iteration,
        env_steps,
        success_rate: m.episodic_return,
        approx_kl: m.approx_kl,
        clip_frac: m.clip_frac,
        entropy: m.entropy,
        explained_variance: m.explained_variance,
        decisions_per_episode: m.episodic_length,
    }
}

pub fn bench_master(b: &MasterBench) -> Result<MasterReport> {
    let run = Run::open(&b.run)?;
    let mut spec = run.spec.clone();
    if let Some(maze) = &b.maze {
        spec.maze = maze.clone();
    }
    spec.maze.validate().map_err(|e| anyhow::anyhow!("maze {e}"))?;
    let h = b.skill_horizon.unwrap_or(spec.budget.skill_horizon).max(1);
    let max_steps = b.max_steps.unwrap_or(spec.budget.maze_episode_length).max(1);
    let updates = b.updates.unwrap_or(u64::from(spec.budget.master_iterations)).max(1);
    let per_update = b.episodes_per_update.unwrap_or(spec.budget.master_episodes_per_update).max(1);
    b.ppo.validate_settings().context("--ppo")?;
    // The new directory is the job as trained here, so `bench maze --run OUT` defaults to it.
    spec.budget.skill_horizon = h;
    spec.budget.maze_episode_length = max_steps;
    spec.budget.master_iterations = u32::try_from(updates).context("--updates: at most 2^32 - 1")?;
    spec.budget.master_episodes_per_update = per_update;
    spec.hyperparameters.master_ppo = b.ppo.clone();
    std::fs::create_dir_all(&b.out).with_context(|| format!("--out: creating {}", b.out.display()))?;
    let results = serde_json::json!({"spec": spec, "source": "metahrl bench master", "from_run": b.run});
    std::fs::write(b.out.join("results.json"), serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("--out: writing {}", b.out.join("results.json").display()))?;

    let plan = plan(&run, &b.settings, &b.inits)?;
    let mut report = MasterReport {
        run: b.run.display().to_string(),
        out: b.out.display().to_string(),
        maze: spec.maze.label(),
        skill_horizon: h,
        max_steps,
        updates,
        episodes_per_update: per_update,
        seed: b.seed,
        settings: BTreeMap::new(),
    };
    for init in run.spec.inits() {
        // The run's initialisations go along (those it has: a `bench learn --run-out` directory
        // holds only the pre-trained one), so the new directory reads as the run does.
        for skill in SkillDirection::ALL {
            let (from, to) = (skill_policy_path(&run.dir, skill, init), skill_policy_path(&b.out, skill, init));
            if !from.is_file() {
                continue;
            }
            std::fs::create_dir_all(to.parent().expect("a skill policy path has a parent directory"))?;
            std::fs::copy(&from, &to).with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
        }
    }
    for (index, setting) in &plan.settings {
        for &init in &plan.inits {
            let s = skills_for(&run, setting, *index, init, b.raw, b.seed, b.threads)?;
            let master_run = MasterRun {
                config: setting.config(),
                maze: spec.maze.clone(),
                skills: s.skills.clone(),
                skill_horizon: h,
                max_steps,
                updates,
                episodes_per_update: per_update,
                // Its own stream beside the fine-tuning's (`[index, init]`), as the pipeline's
                // master stage derives its PPO seed apart from its fine-tuning.
                seed: derive_seed(b.seed, &[*index as u64, init.code(), 2]),
                threads: b.threads,
            };
            let start = Instant::now();
            let mut curve = Vec::new();
            let master = train_master_once(&b.ppo, &master_run, &mut |m, steps| {
                let row = update_row(m, steps);
                tracing::info!(
                    setting = setting.name(),
                    init = init.name(),
                    update = row.update,
                    env_steps = row.env_steps,
                    success = row.success_rate.unwrap_or(f64::NAN),
                    kl = row.approx_kl,
                    clip = row.clip_frac,
                    ent = row.entropy,
                    "master update"
                );
                curve.push(row);
            })
            .map_err(|e| anyhow::anyhow!("training the {} master on {}: {e}", init.name(), setting.name()))?;
            let files = MasterFiles::of(&master_dir_path(&b.out, setting.name(), init));
            std::fs::create_dir_all(&files.dir).with_context(|| format!("creating {}", files.dir.display()))?;
            policy_file::save(&files.master, &master)?;
            for (path, skill) in files.skills().iter().zip(&s.skills) {
                policy_file::save(path, skill)?;
            }
            let cell = MasterCell {
                skills: s.source,
                env_steps: curve.last().map_or(0, |r| r.env_steps),
                wall_s: start.elapsed().as_secs_f64(),
                success_rate_tenths: tenths(&curve, |r| r.success_rate),
                approx_kl_tenths: tenths(&curve, |r| Some(r.approx_kl)),
                clip_frac_tenths: tenths(&curve, |r| Some(r.clip_frac)),
                entropy_tenths: tenths(&curve, |r| Some(r.entropy)),
                explained_variance_tenths: tenths(&curve, |r| Some(r.explained_variance)),
                curve,
            };
            report.settings.entry(setting.name().to_owned()).or_default().insert(init.name().to_owned(), cell);
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(update: u64, success: f64) -> MasterUpdate {
        MasterUpdate {
            update,
            env_steps: update * 10,
            success_rate: Some(success),
            approx_kl: 0.0,
            clip_frac: 0.0,
            entropy: 0.0,
            explained_variance: 0.0,
            decisions_per_episode: None,
        }
    }

    #[test]
    fn tenths_split_the_updates_in_order_and_keep_the_remainder() {
        let curve: Vec<_> = (0..25).map(|i| row(i, i as f64)).collect();
        let t = tenths(&curve, |r| r.success_rate);
        assert_eq!(t.len(), 10);
        // 25 updates: tenths of 2 or 3 updates, every update counted once.
        assert_eq!(t[0], 0.5);
        assert_eq!(t[9], 23.0);
        let short: Vec<_> = (0..3).map(|i| row(i, 1.0)).collect();
        assert_eq!(tenths(&short, |r| r.success_rate), vec![1.0, 1.0, 1.0]);
    }
}
