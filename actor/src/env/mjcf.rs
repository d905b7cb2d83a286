//! The Ant as MJCF text, generated from an [`EnvConfig`] (and, for the maze task, the maze's
//! wall cells). Written from the environments spec, not copied from any model file.
//!
//! Sizes go into the geometry and MuJoCo derives masses and inertias from density 5 when it
//! compiles, so a new size means a new model: nothing is patched in place.
//!
//! Floor contact: the floor collides with nothing by default (`contype = conaffinity = 0`);
//! one explicit `<pair>` per ant geom carries the anisotropic friction. Test
//! `env_friction` shows which pair coefficient acts along which world axis; see
//! [`PAIR_FRICTION_AXES`].

use std::fmt::Write;

use metahrl_core::EnvConfig;
use metahrl_core::config::LEG_DIRECTIONS;

/// Physics and body constants of the spec; every one is a field so that experiments can vary
/// them without touching the generator.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AntParams {
    /// Seconds per env step (rllab: 0.02 with RK4, frame_skip 1).
    pub timestep: f64,
    /// Nominal torso radius (scaled by `torso_scale`).
    pub torso_radius: f64,
    /// Radius of the hip and upper-leg capsules, and the nominal lower-leg radius.
    pub leg_radius: f64,
    /// Height of the torso in the model's rest pose.
    pub start_z: f64,
    /// Geom density; masses follow sizes.
    pub density: f64,
    pub armature: f64,
    pub damping: f64,
    pub margin: f64,
    pub solref: [f64; 2],
    pub solimp: [f64; 3],
    /// Torsional and rolling friction of the floor pairs (irrelevant at condim 3, kept for
    /// completeness of the five coefficients).
    pub spin_roll_friction: [f64; 3],
    /// Friction of ant-wall contacts (sliding, torsional, rolling).
    pub wall_friction: [f64; 3],
}

impl Default for AntParams {
    fn default() -> Self {
        AntParams {
            timestep: 0.02,
            torso_radius: 0.25,
            leg_radius: 0.08,
            start_z: 0.75,
            density: 5.0,
            armature: 1.0,
            damping: 1.0,
            margin: 0.01,
            solref: [0.02, 1.0],
            solimp: [0.8, 0.8, 0.01],
            spin_roll_friction: [0.005, 0.0001, 0.0001],
            wall_friction: [1.0, 0.5, 0.5],
        }
    }
}

/// Which world axis each of a floor pair's two tangential coefficients acts along: MuJoCo
/// builds a plane contact's frame from its normal (0, 0, 1) with the first tangent along world
/// y and the second along -x (`mju_makeFrame`), so `mu_x` goes second. Proven by the
/// friction test, which fails if this is swapped.
pub const PAIR_FRICTION_AXES: [usize; 2] = [1, 0];

/// A wall: a box standing on the floor, centre (x, y) and half extents (hx, hy, hz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallBox {
    pub center: [f64; 2],
    pub half: [f64; 3],
}

/// Names of the ant's geoms, in the order of the floor pairs: torso, then per leg (leg order)
/// hip link, upper leg, lower leg ("ankle").
pub fn geom_names() -> Vec<String> {
    let mut names = vec!["torso_geom".to_string()];
    for k in 1..=4 {
        names.push(format!("hip_geom_{k}"));
        names.push(format!("thigh_geom_{k}"));
        names.push(format!("ankle_geom_{k}"));
    }
    names
}

/// The floor pair friction: `[tangent1, tangent2, spin, roll1, roll2]` for (mu_x, mu_y).
pub fn pair_friction(friction: [f64; 2], params: &AntParams) -> [f64; 5] {
    let mut f = [0.0; 5];
    f[PAIR_FRICTION_AXES[0]] = friction[0];
    f[PAIR_FRICTION_AXES[1]] = friction[1];
    f[2..].copy_from_slice(&params.spin_roll_friction);
    f
}

fn v2(x: f64, y: f64) -> String {
    format!("{x} {y}")
}

/// The MJCF of an ant in `config`, with `walls` (empty for the skill tasks).
pub fn ant_xml(config: &EnvConfig, params: &AntParams, walls: &[WallBox]) -> String {
    let p = params;
    let mut x = String::with_capacity(8192);
    // `write!` to a String cannot fail.
    let w = &mut x;
    let _ = writeln!(w, r#"<mujoco model="metahrl_ant">"#);
    let _ = writeln!(w, r#"  <compiler angle="degree" inertiafromgeom="true"/>"#);
    let _ = writeln!(w, r#"  <option timestep="{}" integrator="RK4" cone="elliptic"/>"#, p.timestep);
    // Visual only: offscreen buffer size, a light, a checkered floor.
    let _ = writeln!(w, r#"  <visual><global offwidth="1280" offheight="960"/></visual>"#);
    let _ = writeln!(
        w,
        r#"  <asset><texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.7 0.7 0.7" width="64" height="64"/><material name="grid" texture="grid" texrepeat="100 100"/></asset>"#
    );
    let _ = writeln!(w, "  <default>");
    let _ = writeln!(w, r#"    <joint limited="true" armature="{}" damping="{}"/>"#, p.armature, p.damping);
    let _ = writeln!(
        w,
        r#"    <geom condim="3" density="{}" margin="{}" solref="{} {}" solimp="{} {} {}" contype="1" conaffinity="0" rgba="0.8 0.6 0.4 1"/>"#,
        p.density, p.margin, p.solref[0], p.solref[1], p.solimp[0], p.solimp[1], p.solimp[2]
    );
    let _ = writeln!(w, "  </default>");
    let _ = writeln!(w, "  <worldbody>");
    let _ = writeln!(
        w,
        r#"    <light directional="true" pos="0 0 10" dir="-0.3 -0.3 -1"/>
    <geom name="floor" type="plane" pos="0 0 0" size="100 100 0.1" contype="0" conaffinity="0" material="grid" rgba="0.9 0.9 0.9 1"/>"#
    );
    for (i, wall) in walls.iter().enumerate() {
        let _ = writeln!(
            w,
            r#"    <geom name="wall_{i}" type="box" pos="{} {} {}" size="{} {} {}" contype="0" conaffinity="1" friction="{} {} {}" rgba="0.4 0.4 0.5 1"/>"#,
            wall.center[0],
            wall.center[1],
            wall.half[2],
            wall.half[0],
            wall.half[1],
            wall.half[2],
            p.wall_friction[0],
            p.wall_friction[1],
            p.wall_friction[2]
        );
    }
    let r = p.leg_radius;
    let _ = writeln!(w, r#"    <body name="torso" pos="0 0 {}">"#, p.start_z);
    let _ = writeln!(w, r#"      <freejoint name="root"/>"#);
    let _ =
        writeln!(w, r#"      <geom name="torso_geom" type="sphere" size="{}"/>"#, p.torso_radius * config.torso_scale);
    for (leg, d) in LEG_DIRECTIONS.iter().enumerate() {
        let k = leg + 1;
        let (dx, dy) = (d[0], d[1]);
        // Legs 1 and 4 bend their ankles through positive angles, legs 2 and 3 through negative.
        // The axis is chosen so that the lower leg bends towards the floor in that range.
        let (axis, range) = if leg == 0 || leg == 3 { (v2(-dy, dx), "30 70") } else { (v2(dy, -dx), "-70 -30") };
        let ankle_r = r * config.ankle_scale[leg];
        let _ = writeln!(w, r#"      <body name="leg_{k}" pos="0 0 0">"#);
        let _ = writeln!(
            w,
            r#"        <geom name="hip_geom_{k}" type="capsule" fromto="0 0 0 {} 0" size="{r}"/>"#,
            v2(0.2 * dx, 0.2 * dy)
        );
        let _ = writeln!(w, r#"        <body name="thigh_{k}" pos="{} 0">"#, v2(0.2 * dx, 0.2 * dy));
        let _ =
            writeln!(w, r#"          <joint name="hip_{k}" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>"#);
        let _ = writeln!(
            w,
            r#"          <geom name="thigh_geom_{k}" type="capsule" fromto="0 0 0 {} 0" size="{r}"/>"#,
            v2(0.2 * dx, 0.2 * dy)
        );
        let _ = writeln!(w, r#"          <body name="shin_{k}" pos="{} 0">"#, v2(0.2 * dx, 0.2 * dy));
        let _ = writeln!(
            w,
            r#"            <joint name="ankle_{k}" type="hinge" pos="0 0 0" axis="{axis} 0" range="{range}"/>"#
        );
        let _ = writeln!(
            w,
            r#"            <geom name="ankle_geom_{k}" type="capsule" fromto="0 0 0 {} 0" size="{ankle_r}"/>"#,
            v2(0.4 * dx, 0.4 * dy)
        );
        let _ = writeln!(w, "          </body>");
        let _ = writeln!(w, "        </body>");
        let _ = writeln!(w, "      </body>");
    }
    let _ = writeln!(w, "    </body>");
    let _ = writeln!(w, "  </worldbody>");
    let f = pair_friction(config.friction, p);
    let _ = writeln!(w, "  <contact>");
    for g in geom_names() {
        let _ = writeln!(
            w,
            r#"    <pair geom1="floor" geom2="{g}" condim="3" friction="{} {} {} {} {}" margin="{}" solref="{} {}" solimp="{} {} {}"/>"#,
            f[0], f[1], f[2], f[3], f[4], p.margin, p.solref[0], p.solref[1], p.solimp[0], p.solimp[1], p.solimp[2]
        );
    }
    let _ = writeln!(w, "  </contact>");
    let _ = writeln!(w, "  <actuator>");
    for k in 1..=4 {
        for j in ["hip", "ankle"] {
            let _ = writeln!(
                w,
                r#"    <motor name="{j}_{k}_motor" joint="{j}_{k}" gear="1" ctrllimited="true" ctrlrange="-{c} {c}"/>"#,
                c = config.ctrl_range
            );
        }
    }
    let _ = writeln!(w, "  </actuator>");
    let _ = writeln!(w, "</mujoco>");
    x
}

/// A box of half extents (0.1, 0.1, 0.05) resting on the same floor as the ant, touching it
/// through the same kind of `<pair>` (same friction mapping, margin, solver parameters and
/// cone) and free to slide: the friction test pushes it along x and y.
pub fn friction_probe_xml(friction: [f64; 2], params: &AntParams) -> String {
    let p = params;
    let f = pair_friction(friction, p);
    format!(
        r#"<mujoco model="friction_probe">
  <option timestep="{ts}" integrator="RK4" cone="elliptic"/>
  <worldbody>
    <geom name="floor" type="plane" size="100 100 0.1" contype="0" conaffinity="0"/>
    <body name="box" pos="0 0 0.05">
      <freejoint/>
      <geom name="box_geom" type="box" size="0.1 0.1 0.05" density="{density}" contype="1" conaffinity="0"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="floor" geom2="box_geom" condim="3" friction="{f0} {f1} {f2} {f3} {f4}" margin="{m}" solref="{r0} {r1}" solimp="{i0} {i1} {i2}"/>
  </contact>
</mujoco>"#,
        ts = p.timestep,
        density = p.density,
        f0 = f[0],
        f1 = f[1],
        f2 = f[2],
        f3 = f[3],
        f4 = f[4],
        m = p.margin,
        r0 = p.solref[0],
        r1 = p.solref[1],
        i0 = p.solimp[0],
        i1 = p.solimp[1],
        i2 = p.solimp[2],
    )
}
