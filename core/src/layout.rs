//! Observation and action layouts (environments spec, "Observation" and "Master observation").

/// Skill observation: qpos without x, y (z, torso quaternion, 8 joint angles) then qvel (14).
pub const SKILL_OBS_DIM: usize = 27;
/// The Ant's 8 motors; policy actions live in [-1, 1] and are scaled by `ctrl_range`.
pub const ACT_DIM: usize = 8;
/// 20 rays x 2 channels (wall, goal).
pub const N_RAYS: usize = 20;
pub const SENSOR_DIM: usize = 2 * N_RAYS;
/// Master observation: the skill observation followed by the sensor readings.
pub const MASTER_OBS_DIM: usize = SKILL_OBS_DIM + SENSOR_DIM;
/// The four skills +x, -x, +y, -y.
pub const N_SKILLS: usize = 4;
/// Hidden layers of every network (the paper: 3 layers of 64 units, tanh).
pub const HIDDEN: [usize; 3] = [64, 64, 64];

/// Index ranges inside the skill observation.
pub mod skill_obs {
    use std::ops::Range;
    /// Torso height.
    pub const Z: usize = 0;
    /// Torso orientation quaternion (w, x, y, z).
    pub const QUAT: Range<usize> = 1..5;
    /// Hip and ankle angles, leg by leg.
    pub const JOINT_POS: Range<usize> = 5..13;
    /// qvel: torso linear (3) and angular (3) velocity, then the 8 joint velocities.
    pub const QVEL: Range<usize> = 13..27;
}
