//! The tasks on top of the body: skill rewards from the centre-of-mass velocity, the mazes and
//! their sensor readings against hand-computed values.

use std::f64::consts::PI;

use metahrl_actor::env::maze::{Cell, MAZE1, Maze};
use metahrl_actor::env::sensor::{Hit, RaySensor, SensorParams, cast};
use metahrl_actor::env::{Ant, Env, EnvParams, MazeEnv, SkillEnv};
use metahrl_core::layout::{MASTER_OBS_DIM, N_RAYS};
use metahrl_core::maze::{MazeLayout, MazeSpec};
use metahrl_core::rng::Rng;
use metahrl_core::task::SkillRewardOptions;
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, SkillDirection};

/// Ant at (x, y) with yaw `heading`, standing, with torso linear velocity (vx, vy).
fn pose(x: f64, y: f64, heading: f64, vx: f64, vy: f64) -> ([f64; Ant::NQ], [f64; Ant::NV]) {
    let mut qpos = [0.0; Ant::NQ];
    qpos[..3].copy_from_slice(&[x, y, 0.55]);
    qpos[3..7].copy_from_slice(&[(heading / 2.0).cos(), 0.0, 0.0, (heading / 2.0).sin()]);
    let mut qvel = [0.0; Ant::NV];
    qvel[0] = vx;
    qvel[1] = vy;
    (qpos, qvel)
}

#[test]
fn each_skill_reward_is_the_papers_formula_of_the_com_velocity() {
    let (vx, vy) = (0.7, -0.3);
    let mut env = SkillEnv::new(
        &EnvConfig::default(),
        &EnvParams::default(),
        SkillDirection::PlusX,
        SkillRewardOptions::VELOCITY_ONLY,
        1000,
    )
    .unwrap();
    let (qpos, qvel) = pose(1.0, 2.0, 0.3, vx, vy);
    env.ant.set_state(&qpos, &qvel);
    // Every body translates with the torso, so the centre of mass moves at (vx, vy).
    let v = env.ant.com_velocity();
    assert!((v[0] - vx).abs() < 1e-12 && (v[1] - vy).abs() < 1e-12, "{v:?}");
    let expected = [vx - 2.0 * vy.abs(), -vx - 2.0 * vy.abs(), vy - 2.0 * vx.abs(), -vy - 2.0 * vx.abs()];
    for (d, want) in SkillDirection::ALL.into_iter().zip(expected) {
        env.direction = d;
        let got = env.reward_for(v, &[0.0; 8]);
        assert!((got - want).abs() < 1e-12, "{}: {got} vs {want}", d.name());
    }
    // The optional rllab terms, on clipped actions.
    env.direction = SkillDirection::PlusY;
    env.reward = SkillRewardOptions { contact_cost_weight: 0.0, ..SkillRewardOptions::RLLAB };
    let a = [0.5, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1];
    let cost = 0.005 * (0.25 + 1.0 + 0.01);
    let want = vy - 2.0 * vx.abs() - cost + 0.05;
    assert!((env.reward_for(v, &a) - want).abs() < 1e-7);
    // The authors' drift weight of 3 in place of the paper's 2.
    env.reward.drift_weight = 3.0;
    let want = vy - 3.0 * vx.abs() - cost + 0.05;
    assert!((env.reward_for(v, &a) - want).abs() < 1e-7);
}

#[test]
fn a_step_rewards_the_velocity_after_the_step() {
    let mut env = SkillEnv::new(
        &EnvConfig::default(),
        &EnvParams::default(),
        SkillDirection::MinusY,
        SkillRewardOptions::VELOCITY_ONLY,
        1000,
    )
    .unwrap();
    env.reset(&mut Rng::new(3));
    for _ in 0..20 {
        let step = env.step(&[0.3, -0.2, 0.1, 0.9, -0.5, 0.4, 0.0, -1.0]);
        let v = env.ant.com_velocity();
        assert_eq!(step.reward, -v[1] - 2.0 * v[0].abs());
    }
}

#[test]
fn maze_1_parses_and_maze_2_is_its_reflection() {
    let m1 = MazeSpec::default().grid().unwrap();
    assert_eq!((m1.start, m1.goal), ((1, 1), (3, 1)));
    assert_eq!(m1.cell_center(m1.start), [0.0, 0.0]);
    assert_eq!(m1.cell_center(m1.goal), [0.0, 4.0]);
    // The wall boxes cover exactly the 18 wall cells.
    let walls = metahrl_actor::env::maze::walls(&m1, 1.0);
    assert_eq!(walls.len(), 18);
    let mut wall_cells = 0;
    for i in 0..5 {
        for j in 0..5 {
            let [x, y] = m1.cell_center((i, j));
            let covered = walls.iter().any(|w| {
                (x - w.center[0]).abs() < w.half[0] && (y - w.center[1]).abs() < w.half[1] && w.half[2] == 0.5
            });
            assert_eq!(covered, m1.cells[i][j] == Cell::Wall, "cell ({i}, {j})");
            wall_cells += covered as usize;
        }
    }
    assert_eq!(wall_cells, 18);
    let area: f64 = walls.iter().map(|w| 4.0 * w.half[0] * w.half[1]).sum();
    assert_eq!(area, 18.0 * 4.0);
    let m2 = MazeSpec { layout: MazeLayout::Maze2, ..MazeSpec::default() }.grid().unwrap();
    assert_eq!((m2.start, m2.goal), ((3, 1), (1, 1)));
    for i in 0..5 {
        assert_eq!(m2.cells[i], m1.cells[4 - i]);
    }
    // In world coordinates Maze 2's goal is Maze 1's goal mirrored through the start row.
    assert_eq!(m2.cell_center(m2.goal), [0.0, -4.0]);
    assert_eq!(Maze::parse(MAZE1, 2.0).unwrap(), m1);
    assert!(m1.in_goal(0.9, 4.9) && !m1.in_goal(1.1, 4.0) && !m1.in_goal(0.0, 0.0));
    assert_eq!(m1.cell_at(0.0, 4.0), Some((3, 1)));
    assert_eq!(m1.cells[2][1], Cell::Wall);
}

#[test]
fn bad_grids_are_named() {
    for (text, needle) in [
        ("1 1\n1 g", "no start"),
        ("r 0\n0 0", "no goal"),
        ("r g r", "a second start"),
        ("r g\n0", "has 1 cells, row 0 has 2"),
        ("r g x", "unknown cell \"x\""),
        ("r 1 g", "cannot be reached"),
    ] {
        let err = Maze::parse(text, 2.0).unwrap_err().to_string();
        assert!(err.contains(needle), "{text:?}: {err}");
    }
}

/// Ray k's angle offset for 20 rays over pi: -pi/2 + (2k+1) pi / 40.
fn ray_angle(k: usize) -> f64 {
    -PI / 2.0 + (2 * k + 1) as f64 * PI / 40.0
}

#[test]
fn sensor_readings_match_hand_computed_values_in_maze_1() {
    let mut env = MazeEnv::new(&EnvConfig::default(), &EnvParams::default(), &MazeSpec::default(), 10_000).unwrap();
    let mut out = [0.0f32; 2 * N_RAYS];

    // At the start, facing +x: ray 10 (pi/40 left of the heading) runs along the start row and
    // hits the east wall cell, whose face is at x = 5: d = 5 / cos(pi/40).
    let (qpos, qvel) = pose(0.0, 0.0, 0.0, 0.0, 0.0);
    env.ant.set_state(&qpos, &qvel);
    env.sense(&mut out);
    assert!((ray_angle(10) - PI / 40.0).abs() < 1e-15);
    let d = 5.0 / (PI / 40.0).cos();
    assert!((out[10] as f64 - (10.0 - d) / 10.0).abs() < 1e-6, "wall {}", out[10]);
    assert_eq!(out[N_RAYS + 10], 0.0);
    // Ray 19 points almost straight left (+y): the wall cell above the start, face at y = 1.
    let d = 1.0 / ray_angle(19).sin();
    assert!((out[19] as f64 - (10.0 - d) / 10.0).abs() < 1e-6, "wall {}", out[19]);

    // In the goal row at (2, 4), facing -x: ray 10 (angle pi + pi/40) hits the goal cell's east
    // face at x = 1: d = 1 / cos(pi/40).
    let (qpos, qvel) = pose(2.0, 4.0, PI, 0.0, 0.0);
    env.ant.set_state(&qpos, &qvel);
    env.sense(&mut out);
    let d = 1.0 / (PI / 40.0).cos();
    assert!((out[N_RAYS + 10] as f64 - (10.0 - d) / 10.0).abs() < 1e-6, "goal {}", out[N_RAYS + 10]);
    assert_eq!(out[10], 0.0);
    // Ray 9 (pi - pi/40) also sees the goal, from just above the row centre.
    assert!(out[N_RAYS + 9] > 0.89 && out[9] == 0.0);

    // A miss: with a range of 3 the start row's east wall (d = 5.01) is out of reach.
    let short = RaySensor::new(SensorParams { range: 3.0, ..SensorParams::default() }).unwrap();
    short.read(&env.maze, 0.0, 0.0, 0.0, &mut out);
    assert_eq!((out[10], out[N_RAYS + 10]), (0.0, 0.0));
    // And outside the maze, looking away from it, nothing is hit at the default range.
    assert_eq!(cast(&env.maze, 20.0, 0.0, 0.0, 10.0), None);
    // Looking back at it from x = 10, the east wall's outer face (x = 7) is 3 away.
    assert_eq!(cast(&env.maze, 10.0, 0.0, PI, 10.0), Some(Hit::Wall(3.0)));
}

#[test]
fn the_master_observation_is_the_skill_observation_then_the_sensors() {
    let mut env = MazeEnv::new(&EnvConfig::default(), &EnvParams::default(), &MazeSpec::default(), 10_000).unwrap();
    env.reset(&mut Rng::new(5));
    let mut obs = [0.0f32; MASTER_OBS_DIM];
    env.observe(&mut obs);
    let mut skill = [0.0f32; 27];
    env.ant.observe(&mut skill);
    let mut sensors = [0.0f32; 40];
    env.sense(&mut sensors);
    assert_eq!(&obs[..27], &skill);
    assert_eq!(&obs[27..], &sensors);
}

#[test]
fn entering_the_goal_cell_ends_the_maze_episode_with_reward_1() {
    let mut env = MazeEnv::new(&EnvConfig::default(), &EnvParams::default(), &MazeSpec::default(), 10_000).unwrap();
    // Just outside the goal cell's east face, sliding west into it.
    let (qpos, qvel) = pose(1.3, 4.0, 0.0, -3.0, 0.0);
    env.ant.set_state(&qpos, &qvel);
    let mut reached = None;
    for i in 0..20 {
        let step = env.step(&[0.0; 8]);
        if let Some(end) = step.end {
            reached = Some((i, end, step.reward));
            break;
        }
        assert_eq!(step.reward, 0.0);
    }
    let (_, end, reward) = reached.expect("the ant reaches the goal");
    assert_eq!((end, reward), (EpisodeEnd::Goal, 1.0));
    assert!(env.maze.in_goal(env.ant.com_position()[0], env.ant.com_position()[1]));
}

#[test]
fn the_top_down_picture_shows_walls_goal_and_path() {
    use metahrl_actor::render::{CELL_PX, render_maze_path};
    let maze = MazeSpec::default().grid().unwrap();
    let out = std::env::temp_dir().join(format!("metahrl_env_maze_{}.png", std::process::id()));
    // From the start east along its row, then north up the right-hand corridor.
    render_maze_path(&maze, &[[0.0, 0.0], [4.0, 0.0], [4.0, 2.0]], &out).unwrap();
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().expect("a decoded header gives the frame size")];
    let info = reader.next_frame(&mut buf).unwrap();
    std::fs::remove_file(&out).unwrap();
    assert_eq!((info.width as usize, info.height as usize), (5 * CELL_PX, 5 * CELL_PX));
    // Pixel of world (x, y): row 0 (lowest y) is the bottom of the image.
    let px = |x: f64, y: f64| {
        let u = ((x / 2.0 + 1.5) * CELL_PX as f64) as usize;
        let v = ((5.0 - (y / 2.0 + 1.5)) * CELL_PX as f64) as usize;
        let i = (v * info.width as usize + u) * 3;
        [buf[i], buf[i + 1], buf[i + 2]]
    };
    assert_eq!(px(0.0, 2.0), [70, 70, 90], "the wall cell above the start");
    assert_eq!(px(0.0, 4.3), [120, 200, 120], "the goal cell");
    assert_eq!(px(2.0, 0.0), [220, 40, 40], "the path along the start row");
    assert_eq!(px(4.0, 1.0), [220, 40, 40], "the path up the corridor");
    assert_eq!(px(2.0, 4.0), [240, 240, 240], "a free cell off the path");
}

/// Random starts: a share of episodes start turned, moving and mid-stride, drawn from the
/// episode's own stream (the same seed, the same start); the reset pose is untouched by them.
#[test]
fn random_skill_starts_are_seeded_and_within_their_ranges() {
    use metahrl_core::rng::Rng;
    use metahrl_core::task::SkillStart;
    let start = SkillStart { fraction: 1.0, heading_range: 0.5, speed: 2.0, joint_spread: 0.5, joint_speed: 2.0 };
    let mut env = SkillEnv::new(
        &EnvConfig::default(),
        &EnvParams::default(),
        SkillDirection::PlusX,
        SkillRewardOptions::default(),
        100,
    )
    .unwrap();
    let observe = |env: &mut SkillEnv, seed: u64| {
        env.reset(&mut Rng::new(seed));
        let mut obs = [0f32; 27];
        env.observe(&mut obs);
        (obs, env.ant.heading(), env.ant.com_velocity())
    };
    let (reset_obs, reset_heading, _) = observe(&mut env, 3);
    env.start = start;
    let (a, heading, v) = observe(&mut env, 3);
    let (b, _, _) = observe(&mut env, 3);
    assert_eq!(a, b, "the same seed, the same start");
    assert_ne!(a, reset_obs, "a random start is not the reset pose");
    assert!(heading.abs() <= 0.5 + 0.05 && (heading - reset_heading).abs() > 1e-6, "heading {heading}");
    assert!(v[0].hypot(v[1]) <= 2.5, "planar speed {v:?}");
    // The first 13 + 14 values stay finite and the ant stands: the start is a physical state.
    assert!(a.iter().all(|x| x.is_finite()) && (0.2..1.0).contains(&env.ant.torso_position()[2]));
    env.start = SkillStart::RESET;
    assert_eq!(observe(&mut env, 3).0, reset_obs, "without random starts the reset is as it was");
}

/// A takeover's prefix runs outside the episode: the clock starts after it, and a prefix in
/// which the ant falls reports it, so the rollout can start again from a reset.
#[test]
fn a_prefix_restarts_the_clock_and_reports_a_fall() {
    use metahrl_core::rng::Rng;
    let mut env = SkillEnv::new(
        &EnvConfig::default(),
        &EnvParams::default(),
        SkillDirection::PlusX,
        SkillRewardOptions::default(),
        100,
    )
    .unwrap();
    env.reset(&mut Rng::new(4));
    let still = |_: &[f32], a: &mut [f32]| a.fill(0.0);
    assert!(env.run_prefix(150, &mut { still }), "a standing ant does not fall");
    assert_eq!(env.steps(), 0, "the prefix is not on the episode's clock");
    // With the healthy band above the standing torso, the first prefix step is a fall.
    env.termination.z_range = [0.9, 1.0];
    env.reset(&mut Rng::new(4));
    assert!(!env.run_prefix(10, &mut { still }));
}

/// The waypoint oracle decides again mid-way through a skill's h steps, the cell oracle only
/// every h steps; both run the rollout's loop and report how far along the path the ant got.
#[test]
fn oracle_arms_run_hierarchy_episodes() {
    use metahrl_actor::hierarchy::{Arm, Hierarchy, run_episode};
    use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};
    use metahrl_core::task::PolicyBundle;
    let skill = |seed: u64| {
        let mut rng = metahrl_core::rng::Rng::new(seed);
        let shape = MlpShape::new(27, &[8], 8);
        let mut params = shape.init(&mut rng, 0.5);
        params.extend([-1.0f32; 8]);
        let cshape = MlpShape::new(27, &[8], 1);
        std::sync::Arc::new(PolicyBundle {
            version: 1,
            policy: PolicyNet::new(shape, Head::Gaussian { act_dim: 8 }, params).unwrap(),
            critic: Mlp::new(cshape.clone(), vec![0.0; cshape.n_params()]).unwrap(),
            normalizer: ObsNormalizer::identity(27),
        })
    };
    let h = Hierarchy {
        config: EnvConfig::default(),
        maze: MazeSpec::default(),
        skills: [skill(1), skill(2), skill(3), skill(4)],
        master: None,
        skill_horizon: 100,
        max_steps: 300,
    };
    let cell = run_episode(&h, Arm::CellOracle, 5).unwrap();
    assert!(cell.choices.len() <= 3 && cell.env_steps <= 300, "{:?}", cell.choices);
    assert!(cell.choices.iter().all(|&c| c < 4) && cell.furthest_cell < 7);
    assert_eq!(cell.path.len() as u32, cell.env_steps + 1);
    let again = run_episode(&h, Arm::CellOracle, 5).unwrap();
    assert_eq!((again.env_steps, again.choices), (cell.env_steps, cell.choices), "a pure function of the seed");
    assert!(matches!(run_episode(&h, Arm::Master, 5), Err(metahrl_actor::hierarchy::HierarchyError::NoMaster)));
    // The random arm draws every skill over 30 decisions, from the episode's seed alone.
    let h = Hierarchy { skill_horizon: 10, ..h };
    let random = run_episode(&h, Arm::Random, 5).unwrap();
    assert_eq!(random.choices.len(), 30, "{:?}", random.choices);
    assert!((0..4).all(|k| random.choices.contains(&k)), "{:?}", random.choices);
    assert_eq!(run_episode(&h, Arm::Random, 5).unwrap().choices, random.choices, "a pure function of the seed");
    assert_ne!(run_episode(&h, Arm::Random, 6).unwrap().choices, random.choices, "another seed, other draws");
}
