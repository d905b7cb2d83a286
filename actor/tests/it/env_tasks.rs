//! The tasks on top of the body: skill rewards from the centre-of-mass velocity, the mazes and
//! their sensor readings against hand-computed values.

use std::f64::consts::PI;

use metahrl_actor::env::maze::{Cell, MAZE1, Maze};
use metahrl_actor::env::sensor::{Hit, RaySensor, SensorParams, cast};
use metahrl_actor::env::{Ant, Env, EnvParams, MazeEnv, SkillEnv};
use metahrl_core::layout::{MASTER_OBS_DIM, N_RAYS};
use metahrl_core::rng::Rng;
use metahrl_core::task::{MazeId, SkillRewardOptions};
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
    env.reward = SkillRewardOptions { ctrl_cost_weight: 0.005, contact_cost_weight: 0.0, survive_bonus: 0.05 };
    let a = [0.5, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1];
    let cost = 0.005 * (0.25 + 1.0 + 0.01);
    let want = vy - 2.0 * vx.abs() - cost + 0.05;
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
    let m1 = Maze::named(MazeId::Maze1, 2.0).unwrap();
    assert_eq!((m1.start, m1.goal), ((1, 1), (3, 1)));
    assert_eq!(m1.cell_center(m1.start), [0.0, 0.0]);
    assert_eq!(m1.cell_center(m1.goal), [0.0, 4.0]);
    // The wall boxes cover exactly the 18 wall cells.
    let walls = m1.walls(1.0);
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
    let m2 = Maze::named(MazeId::Maze2, 2.0).unwrap();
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
        ("r g r", "more than one start"),
        ("r g\n0", "row 1 has 1 cells"),
        ("r g x", "unknown cell `x`"),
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
    let mut env = MazeEnv::new(&EnvConfig::default(), &EnvParams::default(), MazeId::Maze1, 10_000).unwrap();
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
    let mut env = MazeEnv::new(&EnvConfig::default(), &EnvParams::default(), MazeId::Maze1, 10_000).unwrap();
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
    let mut env = MazeEnv::new(&EnvConfig::default(), &EnvParams::default(), MazeId::Maze1, 10_000).unwrap();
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
    let maze = Maze::named(MazeId::Maze1, 2.0).unwrap();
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
