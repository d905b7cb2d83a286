//! The link to MuJoCo: models compiled from MJCF text through mujoco-rs.

use mujoco_rs::prelude::*;

/// MuJoCo refused a model.
#[derive(Debug, thiserror::Error)]
#[error("MuJoCo could not compile the model: {0}")]
pub struct CompileError(String);

/// Compiles MJCF text into a model.
pub fn compile(xml: &str) -> Result<MjModel, CompileError> {
    MjModel::from_xml_string(xml).map_err(|e| CompileError(e.to_string()))
}

/// The MuJoCo version the linked library reports, e.g. 3017000 for 3.17.0.
pub fn mujoco_version() -> i32 {
    // SAFETY: mj_version reads a compile-time constant of the library and has no preconditions.
    unsafe { mujoco_rs::mujoco_c::mj_version() }
}
