//! Rollouts as pure functions of their task: bit-identical twice and on any number of
//! threads, different with a different seed; invalid tasks are errors naming what is wrong.

use std::sync::Arc;

use metahrl_actor::rollout;
use metahrl_core::layout::{ACT_DIM, HIDDEN, MASTER_OBS_DIM, N_SKILLS, SKILL_OBS_DIM};
use metahrl_core::maze::{MazeLayout, MazeSpec, SkillStall};
use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};
use metahrl_core::rng::Rng;
use metahrl_core::task::{PolicyBundle, RolloutLength, SkillRewardOptions, Takeover, TaskKind};
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, RolloutTask, SkillDirection};

fn bundle(obs: usize, head: Head, seed: u64) -> Arc<PolicyBundle> {
    let mut rng = Rng::new(seed);
    let out = match head {
        Head::Gaussian { act_dim } => act_dim,
        Head::Categorical { n } => n,
    };
    let shape = MlpShape::new(obs, &HIDDEN, out);
    let mut params = shape.init(&mut rng, 1.0);
    if let Head::Gaussian { act_dim } = head {
        params.extend(std::iter::repeat_n(-0.5f32, act_dim));
    }
    let cshape = MlpShape::new(obs, &HIDDEN, 1);
    let critic = Mlp::new(cshape.clone(), cshape.init(&mut rng, 1.0)).unwrap();
    let policy = PolicyNet::new(shape, head, params).unwrap();
    Arc::new(PolicyBundle { version: 1, policy, critic, normalizer: ObsNormalizer::identity(obs) })
}

fn skill_bundle(seed: u64) -> Arc<PolicyBundle> {
    bundle(SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }, seed)
}

fn skill_task(seed: u64) -> RolloutTask {
    RolloutTask {
        task_id: 7,
        seed,
        env: EnvConfig { friction: [0.3, 0.6], torso_scale: 1.1, ankle_scale: [0.9; 4], ctrl_range: 50.0 },
        kind: TaskKind::Skill {
            direction: SkillDirection::PlusY,
            reward: SkillRewardOptions::default(),
            start: metahrl_core::task::SkillStart::RESET,
            takeover: None,
            arena: None,
        },
        policy: skill_bundle(1),
        length: RolloutLength::Steps(250),
        max_episode_steps: 100,
        deterministic: false,
    }
}

fn maze_task(seed: u64) -> RolloutTask {
    RolloutTask {
        task_id: 8,
        seed,
        env: EnvConfig::default(),
        kind: TaskKind::Maze {
            maze: MazeSpec { layout: MazeLayout::Maze2, ..MazeSpec::default() },
            skill_horizon: 25,
            skills: [skill_bundle(2), skill_bundle(3), skill_bundle(4), skill_bundle(5)],
            deterministic_skills: false,
        },
        policy: bundle(MASTER_OBS_DIM, Head::Categorical { n: N_SKILLS }, 6),
        length: RolloutLength::Episodes(1),
        max_episode_steps: 300,
        deterministic: false,
    }
}

#[test]
fn a_skill_rollout_is_bit_identical_twice_and_differs_with_the_seed() {
    let task = skill_task(11);
    let a = rollout::run(&task).unwrap();
    let b = rollout::run(&task).unwrap();
    a.validate().unwrap();
    assert_eq!(a.digest(), b.digest());
    assert_eq!((a.len(), a.obs_dim, a.act_dim), (250, SKILL_OBS_DIM, ACT_DIM));
    // 250 steps with a 100-step limit: unless the ant fell, two time limits then a cut.
    let last = a.episodes.last().unwrap();
    assert_eq!(last.end, EpisodeEnd::RolloutEnd);
    assert_ne!(last.bootstrap_value, 0.0);
    for e in &a.episodes {
        assert_eq!(e.env_steps, e.len);
        let sum: f64 = a.rewards[e.start as usize..(e.start + e.len) as usize].iter().map(|&r| r as f64).sum();
        assert!((sum - e.ret).abs() < 1e-3 * (1.0 + e.ret.abs()));
        if e.end.is_terminal() {
            assert_eq!(e.bootstrap_value, 0.0);
        }
    }
    let c = rollout::run(&skill_task(12)).unwrap();
    assert_ne!(a.digest(), c.digest());
    // Episode 0 and episode 1 start from different noise.
    assert_ne!(a.obs[..SKILL_OBS_DIM], a.obs[100 * SKILL_OBS_DIM..101 * SKILL_OBS_DIM]);
}

fn with_takeover(task: &RolloutTask, fraction: f64, steps: [u32; 2]) -> RolloutTask {
    let TaskKind::Skill { direction, reward, start, .. } = task.kind.clone() else { panic!("a skill task") };
    let skills = vec![skill_bundle(31), skill_bundle(32), skill_bundle(33)];
    let takeover = Some(Arc::new(Takeover { fraction, steps, skills }));
    RolloutTask { kind: TaskKind::Skill { direction, reward, start, takeover, arena: None }, ..task.clone() }
}

/// An arena's walls are in the skill task's model: a room whose walls stand within the ant's
/// reach changes the rollout, the same way for the same seed, and without an arena the rollout
/// is the open floor's.
#[test]
fn an_arenas_walls_act_on_the_skill_episodes() {
    let task = skill_task(11);
    let plain = rollout::run(&task).unwrap();
    let mut walled = task.clone();
    if let TaskKind::Skill { arena, .. } = &mut walled.kind {
        // 1 m cells: the walls stand half a metre from the start, inside the legs' 0.8 m reach.
        let rows = vec!["1 1 1 1".into(), "1 r g 1".into(), "1 1 1 1".into()];
        *arena = Some(MazeSpec { layout: MazeLayout::Grid(rows), cell_size: 1.0, wall_height: 1.0, skill_stall: None });
    }
    let a = rollout::run(&walled).unwrap();
    let b = rollout::run(&walled).unwrap();
    a.validate().unwrap();
    assert_eq!(a.digest(), b.digest(), "the same seed, the same walls, the same rollout");
    assert_ne!(a.digest(), plain.digest(), "the walls touch the ant");
    // The reset pose is the open floor's: the walls act only once the ant moves into them.
    assert_eq!(a.obs[..SKILL_OBS_DIM], plain.obs[..SKILL_OBS_DIM]);
}

/// Takeovers: every episode starts where a frozen skill's prefix left the ant, the same for
/// the same seed; the episode's clock, reward and recorded steps start after the prefix; a zero
/// share draws nothing, so the rollout is the one without a takeover.
#[test]
fn takeover_episodes_start_after_a_frozen_skills_prefix() {
    let task = skill_task(11);
    let plain = rollout::run(&task).unwrap();
    let none = rollout::run(&with_takeover(&task, 0.0, [50, 60])).unwrap();
    assert_eq!(none.digest(), plain.digest(), "a zero share changes nothing");
    let t = with_takeover(&task, 1.0, [50, 60]);
    let a = rollout::run(&t).unwrap();
    let b = rollout::run(&t).unwrap();
    a.validate().unwrap();
    assert_eq!(a.digest(), b.digest(), "the same seed, the same prefixes");
    assert_eq!(a.len(), plain.len(), "the prefix is not recorded");
    for e in &a.episodes {
        assert!(e.env_steps == e.len && e.len <= task.max_episode_steps, "the clock starts after the prefix: {e:?}");
    }
    // The reset draws are the same, so a start that differs is the prefix's doing: the ant has
    // moved (its joints and velocities are not those of the reset pose any more).
    let first = |tr: &metahrl_core::Trajectory, e: usize| {
        let s = tr.episodes[e].start as usize * SKILL_OBS_DIM;
        tr.obs[s..s + SKILL_OBS_DIM].to_vec()
    };
    for e in 0..a.episodes.len().min(plain.episodes.len()) {
        assert_ne!(first(&a, e), first(&plain, e), "episode {e} starts from the reset pose");
    }
    let other = rollout::run(&with_takeover(&task, 1.0, [200, 300])).unwrap();
    assert_ne!(other.digest(), a.digest(), "longer prefixes leave other states");
}

#[test]
fn bad_takeovers_are_named() {
    let task = skill_task(11);
    assert!(error_of(&with_takeover(&task, 1.0, [0, 10])).contains("steps"));
    assert!(error_of(&with_takeover(&task, 1.5, [1, 10])).contains("fraction"));
    let mut master_prefix = with_takeover(&task, 1.0, [1, 10]);
    if let TaskKind::Skill { takeover: Some(t), .. } = &mut master_prefix.kind {
        let mut t2 = (**t).clone();
        t2.skills[1] = bundle(MASTER_OBS_DIM, Head::Categorical { n: N_SKILLS }, 5);
        *t = Arc::new(t2);
    }
    assert!(error_of(&master_prefix).contains("takeover.skills[1]"));
}

#[test]
fn a_maze_rollout_is_bit_identical_twice_and_differs_with_the_seed() {
    let task = maze_task(21);
    let a = rollout::run(&task).unwrap();
    a.validate().unwrap();
    assert_eq!(a.digest(), rollout::run(&task).unwrap().digest());
    assert_eq!((a.obs_dim, a.act_dim), (MASTER_OBS_DIM, 1));
    let e = a.episodes[0];
    assert_eq!(a.episodes.len(), 1);
    // 300 env steps in decisions of 25, unless it fell earlier.
    if e.end == EpisodeEnd::TimeLimit {
        assert_eq!((e.len, e.env_steps), (12, 300));
    } else {
        assert!(e.end.is_terminal() && e.env_steps < 300);
    }
    assert!(a.actions.iter().all(|&c| c == c.round() && (0.0..4.0).contains(&c)));
    assert_ne!(a.digest(), rollout::run(&maze_task(22)).unwrap().digest());
}

/// Under a stall rule a choice ends at the first step, `window` or more into it, where the ant
/// advanced less than `min_progress_m` along the chosen skill's direction over the last `window`
/// steps, or after h steps: every choice's end, recorded by the chooser, is where the rule
/// applied to the traced path puts it.
#[test]
fn a_choice_ends_early_when_its_skill_stops_advancing() {
    use metahrl_actor::env::Env;
    use metahrl_core::policy::Actor;
    let (h, window, min_progress) = (25, 10, 0.02);
    let stall = SkillStall { window: window as u32, min_progress_m: min_progress };
    let maze = MazeSpec { layout: MazeLayout::Maze2, skill_stall: Some(stall), ..MazeSpec::default() };
    let mut skills: Vec<Actor> = (2..6).map(|s| Actor::from_bundle(&skill_bundle(s)).unwrap()).collect();
    let mut choices = Vec::new();
    let mut chooser = rollout::ChooseBy(|env: &metahrl_actor::env::MazeEnv, rng: &mut Rng| {
        let choice = rng.below(4) as usize;
        choices.push((env.steps() as usize, choice));
        choice
    });
    let (traj, _, path) =
        rollout::maze_episode(&EnvConfig::default(), &maze, &mut skills, &mut chooser, 21, 300, h as u32).unwrap();
    let steps = traj.episodes[0].env_steps as usize;
    let ends: Vec<usize> = choices.iter().skip(1).map(|&(at, _)| at).chain([steps]).collect();
    let mut early = 0;
    for (&(start, choice), &end) in choices.iter().zip(&ends) {
        let direction = SkillDirection::ALL[choice];
        let along = |k: usize| direction.along(path[k][0], path[k][1]);
        let stalled = |k: usize| k - start >= window && along(k) - along(k - window) < min_progress;
        let mut k = start + 1;
        while k < steps && k - start < h && !stalled(k) {
            k += 1;
        }
        assert_eq!(end, k, "the choice of {choice} from step {start}");
        early += usize::from(end - start < h && end < steps);
    }
    assert!(early > 0 && early < choices.len(), "{early} of {} choices ended early", choices.len());
    // A threshold no skill can reach ends every choice after exactly `window` steps.
    let never = RolloutTask {
        kind: match maze_task(21).kind {
            TaskKind::Maze { maze, skill_horizon, skills, deterministic_skills } => TaskKind::Maze {
                maze: MazeSpec { skill_stall: Some(SkillStall { window: 10, min_progress_m: 100.0 }), ..maze },
                skill_horizon,
                skills,
                deterministic_skills,
            },
            TaskKind::Skill { .. } => unreachable!("maze_task builds a maze task"),
        },
        ..maze_task(21)
    };
    let short = rollout::run(&never).unwrap();
    assert_eq!(short.actions.len(), (short.episodes[0].env_steps as usize).div_ceil(10));
    assert_eq!(short.digest(), rollout::run(&never).unwrap().digest());
}

#[test]
fn tracing_a_maze_rollout_leaves_it_unchanged_and_records_every_step() {
    let task = maze_task(21);
    let (traj, maze, path) = rollout::trace_maze(&task).unwrap();
    assert_eq!(traj.digest(), rollout::run(&task).unwrap().digest(), "watching changed the rollout");
    // The reset position and then one point per env step.
    assert_eq!(path.len(), traj.episodes[0].env_steps as usize + 1);
    let start = maze.cell_center(maze.start);
    assert!((path[0][0] - start[0]).hypot(path[0][1] - start[1]) < 0.5, "{:?} vs {start:?}", path[0]);
    // The ant moves: the path is not one point repeated.
    assert!(path.iter().any(|p| (p[0] - path[0][0]).hypot(p[1] - path[0][1]) > 1e-3));
    assert!(rollout::trace_maze(&skill_task(1)).is_err(), "a skill task has no maze");
}

#[test]
fn batches_match_single_runs_in_task_order_on_any_thread_count() {
    let tasks: Vec<RolloutTask> =
        (0..5).map(|i| if i == 2 { maze_task(i) } else { RolloutTask { task_id: i, ..skill_task(i) } }).collect();
    let single: Vec<[u8; 32]> = tasks.iter().map(|t| rollout::run(t).unwrap().digest()).collect();
    for threads in [1, 3] {
        let batch: Vec<[u8; 32]> =
            rollout::run_batch(&tasks, threads).into_iter().map(|r| r.unwrap().digest()).collect();
        assert_eq!(batch, single, "{threads} threads");
    }
}

fn error_of(task: &RolloutTask) -> String {
    match rollout::run(task) {
        Err(e) => {
            assert_eq!(e.task_id(), task.task_id);
            e.to_string()
        }
        Ok(_) => panic!("task should have been rejected"),
    }
}

#[test]
fn every_invalid_env_config_field_is_named() {
    let ok = skill_task(1).env;
    let cases: Vec<(EnvConfig, &str)> = vec![
        (EnvConfig { friction: [f64::NAN, 1.0], ..ok }, "friction[0]"),
        (EnvConfig { friction: [1.0, -0.1], ..ok }, "friction[1]"),
        (EnvConfig { torso_scale: 0.0, ..ok }, "torso_scale"),
        (EnvConfig { torso_scale: f64::INFINITY, ..ok }, "torso_scale"),
        (EnvConfig { ankle_scale: [-1.0, 1.0, 1.0, 1.0], ..ok }, "ankle_scale[0]"),
        (EnvConfig { ankle_scale: [1.0, 0.0, 1.0, 1.0], ..ok }, "ankle_scale[1]"),
        (EnvConfig { ankle_scale: [1.0, 1.0, 50.0, 1.0], ..ok }, "ankle_scale[2]"),
        (EnvConfig { ankle_scale: [1.0, 1.0, 1.0, f64::NAN], ..ok }, "ankle_scale[3]"),
        (EnvConfig { ctrl_range: -5.0, ..ok }, "ctrl_range"),
    ];
    for (env, field) in cases {
        let msg = error_of(&RolloutTask { env, ..skill_task(1) });
        assert!(msg.contains(field), "{field}: {msg}");
        let msg = error_of(&RolloutTask { env, ..maze_task(1) });
        assert!(msg.contains(field), "{field}: {msg}");
    }
}

#[test]
fn policies_that_do_not_fit_are_named() {
    let wrong_obs = RolloutTask { policy: bundle(26, Head::Gaussian { act_dim: ACT_DIM }, 1), ..skill_task(1) };
    assert!(error_of(&wrong_obs).contains("policy"), "{}", error_of(&wrong_obs));
    let wrong_head = RolloutTask { policy: bundle(SKILL_OBS_DIM, Head::Categorical { n: 8 }, 1), ..skill_task(1) };
    assert!(error_of(&wrong_head).contains("head"));
    let mut truncated = (*skill_bundle(1)).clone();
    truncated.policy.params.pop();
    let msg = error_of(&RolloutTask { policy: Arc::new(truncated), ..skill_task(1) });
    assert!(msg.contains("policy") && msg.contains("parameters"), "{msg}");
    let mut bad_norm = (*skill_bundle(1)).clone();
    bad_norm.normalizer.mean.pop();
    assert!(error_of(&RolloutTask { policy: Arc::new(bad_norm), ..skill_task(1) }).contains("normalizer"));

    let mut task = maze_task(1);
    if let TaskKind::Maze { skills, .. } = &mut task.kind {
        skills[2] = bundle(MASTER_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }, 1);
    }
    assert!(error_of(&task).contains("skills[2]"), "{}", error_of(&task));
    let master_as_skill = RolloutTask { policy: skill_bundle(1), ..maze_task(1) };
    assert!(error_of(&master_as_skill).contains("policy"));
}

#[test]
fn bad_lengths_are_named() {
    assert!(error_of(&RolloutTask { max_episode_steps: 0, ..skill_task(1) }).contains("max_episode_steps"));
    assert!(error_of(&RolloutTask { length: RolloutLength::Steps(0), ..skill_task(1) }).contains("length"));
    let mut task = maze_task(1);
    if let TaskKind::Maze { skill_horizon, .. } = &mut task.kind {
        *skill_horizon = 0;
    }
    assert!(error_of(&task).contains("skill_horizon"));
}
