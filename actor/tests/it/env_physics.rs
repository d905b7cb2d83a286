//! The Ant's physics as the spec defines it: anisotropic floor friction along world x and y,
//! masses that follow sizes, and termination (fell, unstable).

use metahrl_actor::env::mjcf::{self, AntParams};
use metahrl_actor::env::{Ant, Env, EnvParams, SkillEnv, compile_ant};
use metahrl_actor::sim;
use metahrl_core::task::SkillRewardOptions;
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, SkillDirection};
use mujoco_rs::prelude::*;

const G: f64 = 9.81;

/// Pushes the probe box along `axis` at 3 m/s once it rests on the floor, and measures its
/// mean deceleration over 0.4 s from 0.1 s on, while it is still sliding, in units of g.
fn deceleration(friction: [f64; 2], axis: usize, timestep: f64) -> f64 {
    let params = AntParams { timestep, ..AntParams::default() };
    let model = sim::compile(&mjcf::friction_probe_xml(friction, &params)).expect("probe compiles");
    let mut data = model.make_data();
    let steps = |t: f64| (t / timestep).round() as usize;
    for _ in 0..steps(1.0) {
        data.step();
    }
    data.qvel_mut().fill(0.0);
    data.qvel_mut()[axis] = 3.0;
    for _ in 0..steps(0.1) {
        data.step();
    }
    let v0 = data.qvel()[axis];
    for _ in 0..steps(0.4) {
        data.step();
    }
    let v1 = data.qvel()[axis];
    let across = data.qvel()[1 - axis];
    assert!(v1 > 0.1, "the box stopped too early to measure (v = {v1})");
    assert!(across.abs() < 1e-6, "pushing along axis {axis} moved the box across it ({across})");
    (v0 - v1) / 0.4 / G
}

/// Each axis decelerates by its own coefficient, so the `<pair>` tangents line up with world
/// x and y as [`mjcf::PAIR_FRICTION_AXES`] says (swapped, the (0.1, 0.4) cases are off 4x).
///
/// Tolerances: MuJoCo's contacts are soft (solref 0.02 1, solimp 0.8 0.8 0.01) and the env's
/// step is a coarse 0.02 s, so at that step friction reaches mu N only to within about 5%
/// (measured: 0.379 g for mu 0.4, 0.1005 g for 0.1, 0.191 g for 0.2): tolerance 8%. At a
/// 0.002 s step the same model is within 1% (tolerance 2%), which shows the residual is
/// integration, not the axis mapping. The elliptic cone matters: a pyramidal one comes out 13%
/// low along the 0.4 axis.
#[test]
fn friction_acts_along_world_x_and_y_with_its_own_coefficient() {
    for (timestep, tol) in [(0.02, 0.08), (0.002, 0.02)] {
        for (mu_x, mu_y) in [(0.1, 0.4), (0.4, 0.1), (0.2, 0.2), (0.05, 0.05)] {
            let ax = deceleration([mu_x, mu_y], 0, timestep);
            let ay = deceleration([mu_x, mu_y], 1, timestep);
            let what = format!("dt {timestep}, mu ({mu_x}, {mu_y}): decelerations ({ax:.4}, {ay:.4}) g");
            assert!((ax - mu_x).abs() < tol * mu_x, "{what}");
            assert!((ay - mu_y).abs() < tol * mu_y, "{what}");
        }
    }
}

#[test]
fn the_ant_floor_pairs_carry_the_config_friction() {
    let config = EnvConfig { friction: [0.1, 0.4], ..EnvConfig::default() };
    let ant = compile_ant(&config, &EnvParams::default(), &[]).unwrap();
    let m = ant.model();
    assert_eq!(m.pair_friction().len(), mjcf::geom_names().len());
    for f in m.pair_friction() {
        assert_eq!(*f, mjcf::pair_friction([0.1, 0.4], &AntParams::default()));
    }
    // The default floor contact is off: only the pairs touch the floor.
    let floor = m.name_to_id(MjtObjBase::mjOBJ_GEOM, "floor").unwrap();
    assert_eq!((m.geom_contype()[floor], m.geom_conaffinity()[floor]), (0, 0));
}

fn body(ant: &Ant, name: &str) -> usize {
    ant.model().name_to_id(MjtObjBase::mjOBJ_BODY, name).unwrap_or_else(|| panic!("no body {name}"))
}

fn geom(ant: &Ant, name: &str) -> usize {
    ant.model().name_to_id(MjtObjBase::mjOBJ_GEOM, name).unwrap_or_else(|| panic!("no geom {name}"))
}

fn capsule_mass(r: f64, len: f64) -> f64 {
    5.0 * std::f64::consts::PI * (r * r * len + 4.0 / 3.0 * r * r * r)
}

#[test]
fn torso_scale_sets_radius_and_mass() {
    let config = EnvConfig { torso_scale: 1.5, ..EnvConfig::default() };
    let ant = compile_ant(&config, &EnvParams::default(), &[]).unwrap();
    let m = ant.model();
    assert_eq!(m.geom_size()[geom(&ant, "torso_geom")][0], 0.375);
    let mass = 5.0 * 4.0 / 3.0 * std::f64::consts::PI * 0.375f64.powi(3);
    assert!((m.body_mass()[body(&ant, "torso")] - mass).abs() < 1e-9, "{}", m.body_mass()[body(&ant, "torso")]);
    // Cube law against the nominal torso.
    let nominal = compile_ant(&EnvConfig::default(), &EnvParams::default(), &[]).unwrap();
    let ratio = m.body_mass()[body(&ant, "torso")] / nominal.model().body_mass()[body(&nominal, "torso")];
    assert!((ratio - 1.5f64.powi(3)).abs() < 1e-9);
}

#[test]
fn each_ankle_scale_changes_only_its_own_leg() {
    let nominal = compile_ant(&EnvConfig::default(), &EnvParams::default(), &[]).unwrap();
    let len = (0.4f64 * 0.4 * 2.0).sqrt();
    for leg in 0..4 {
        let mut ankle_scale = [1.0; 4];
        ankle_scale[leg] = 0.5;
        let ant = compile_ant(&EnvConfig { ankle_scale, ..EnvConfig::default() }, &EnvParams::default(), &[]).unwrap();
        for k in 0..4 {
            let shin = body(&ant, &format!("shin_{}", k + 1));
            let g = geom(&ant, &format!("ankle_geom_{}", k + 1));
            let r = if k == leg { 0.04 } else { 0.08 };
            assert_eq!(ant.model().geom_size()[g][0], r, "leg {leg} scaled, ankle {k}");
            assert!((ant.model().body_mass()[shin] - capsule_mass(r, len)).abs() < 1e-9, "leg {leg}, shin {k}");
        }
        // Every other body is untouched.
        for b in 0..nominal.model().ffi().nbody as usize {
            let name_is_scaled_shin = b == body(&ant, &format!("shin_{}", leg + 1));
            if !name_is_scaled_shin {
                assert_eq!(ant.model().body_mass()[b], nominal.model().body_mass()[b], "body {b}, leg {leg}");
            }
        }
    }
}

fn skill_env() -> SkillEnv {
    SkillEnv::new(
        &EnvConfig::default(),
        &EnvParams::default(),
        SkillDirection::PlusX,
        SkillRewardOptions::VELOCITY_ONLY,
        1000,
    )
    .unwrap()
}

fn standing() -> ([f64; Ant::NQ], [f64; Ant::NV]) {
    let mut qpos = [0.0; Ant::NQ];
    qpos[2] = 0.55;
    qpos[3] = 1.0;
    (qpos, [0.0; Ant::NV])
}

#[test]
fn an_upright_ant_keeps_going() {
    let mut env = skill_env();
    let (qpos, qvel) = standing();
    env.ant.set_state(&qpos, &qvel);
    for _ in 0..50 {
        assert_eq!(env.step(&[0.0; 8]).end, None);
    }
}

#[test]
fn a_flipped_ant_fell() {
    let mut env = skill_env();
    let (mut qpos, qvel) = standing();
    // Upside down (half a turn about x), torso inside the height band.
    qpos[3..7].copy_from_slice(&[0.0, 1.0, 0.0, 0.0]);
    qpos[2] = 0.5;
    env.ant.set_state(&qpos, &qvel);
    assert_eq!(env.step(&[0.0; 8]).end, Some(EpisodeEnd::Fell));
}

#[test]
fn a_torso_outside_the_height_band_fell() {
    for z in [0.1, 1.5] {
        let mut env = skill_env();
        let (mut qpos, qvel) = standing();
        qpos[2] = z;
        env.ant.set_state(&qpos, &qvel);
        assert_eq!(env.step(&[0.0; 8]).end, Some(EpisodeEnd::Fell), "z = {z}");
    }
}

#[test]
fn a_nan_state_is_unstable_and_no_nan_leaks() {
    for (which, index) in [("qvel", 0usize), ("qvel", 9), ("qpos", 8)] {
        let mut env = skill_env();
        let (mut qpos, mut qvel) = standing();
        if which == "qpos" {
            qpos[index] = f64::NAN;
        } else {
            qvel[index] = f64::NAN;
        }
        env.ant.set_state(&qpos, &qvel);
        let step = env.step(&[0.5; 8]);
        assert_eq!(step.end, Some(EpisodeEnd::Unstable), "{which}[{index}]");
        assert!(step.reward.is_finite());
        let mut obs = [1.0f32; 27];
        env.observe(&mut obs);
        assert!(obs.iter().all(|x| x.is_finite()), "{which}[{index}]: {obs:?}");
        // Further steps stay unstable rather than simulating garbage.
        assert_eq!(env.step(&[0.0; 8]).end, Some(EpisodeEnd::Unstable));
    }
}
