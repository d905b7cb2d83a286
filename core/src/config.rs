//! Environment configurations: the dynamic parameters the paper varies, the named test presets
//! and the training distribution `p(E)` of Algorithm 1.
//!
//! Leg order, everywhere in the project, is the classic Ant's: leg 1 points towards (+x, +y),
//! leg 2 towards (-x, +y), leg 3 towards (-x, -y), leg 4 towards (+x, -y) ([`LEG_DIRECTIONS`]).

use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// Diagonal directions (x, y) of the four legs from the torso centre, in leg order. The ankle
/// joint ranges of the spec (30..70 deg on legs 1 and 4, -70..-30 on legs 2 and 3) follow it.
pub const LEG_DIRECTIONS: [[f64; 2]; 4] = [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]];

/// Largest accepted size multiplier: beyond this the legs interpenetrate the torso or the
/// model stops being an ant.
pub const MAX_SCALE: f64 = 4.0;
/// Largest accepted friction coefficient.
pub const MAX_FRICTION: f64 = 10.0;
/// Largest accepted actuator control range.
pub const MAX_CTRL_RANGE: f64 = 1000.0;

/// One environment configuration: fixed for a whole episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Sliding friction between the ant and the floor along world x and world y.
    pub friction: [f64; 2],
    /// Torso radius multiplier (nominal radius 0.25).
    pub torso_scale: f64,
    /// Lower-leg capsule radius multipliers (nominal 0.08), in leg order.
    pub ankle_scale: [f64; 4],
    /// Actions in [-1, 1] map to motor controls in [-ctrl_range, ctrl_range].
    pub ctrl_range: f64,
}

impl Default for EnvConfig {
    /// The nominal ant: friction 1 as in rllab, unit sizes, the spec's control range 50.
    fn default() -> Self {
        EnvConfig { friction: [1.0, 1.0], torso_scale: 1.0, ankle_scale: [1.0; 4], ctrl_range: 50.0 }
    }
}

/// A rejected configuration value; `field` names it as a user would write it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid {field} = {value}: {reason}")]
pub struct ConfigError {
    pub field: String,
    pub value: f64,
    pub reason: &'static str,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, value: f64, reason: &'static str) -> Self {
        ConfigError { field: field.into(), value, reason }
    }
}

fn check_range(field: String, value: f64, lo_exclusive: bool, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if !value.is_finite() {
        return Err(ConfigError::new(field, value, "must be finite"));
    }
    let below = if lo_exclusive { value <= lo } else { value < lo };
    if below {
        let reason = if lo_exclusive { "must be positive" } else { "must not be negative" };
        return Err(ConfigError::new(field, value, reason));
    }
    if value > hi {
        return Err(ConfigError::new(field, value, "is too large"));
    }
    Ok(())
}

impl EnvConfig {
    /// Builds and validates a configuration.
    pub fn new(
        friction: [f64; 2],
        torso_scale: f64,
        ankle_scale: [f64; 4],
        ctrl_range: f64,
    ) -> Result<Self, ConfigError> {
        let config = EnvConfig { friction, torso_scale, ankle_scale, ctrl_range };
        config.validate()?;
        Ok(config)
    }

    /// Checks every field; the error names the first bad one (`friction[1]`, `ankle_scale[2]`...).
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (i, &mu) in self.friction.iter().enumerate() {
            check_range(format!("friction[{i}]"), mu, false, 0.0, MAX_FRICTION)?;
        }
        check_range("torso_scale".into(), self.torso_scale, true, 0.0, MAX_SCALE)?;
        for (i, &a) in self.ankle_scale.iter().enumerate() {
            check_range(format!("ankle_scale[{i}]"), a, true, 0.0, MAX_SCALE)?;
        }
        check_range("ctrl_range".into(), self.ctrl_range, true, 0.0, MAX_CTRL_RANGE)?;
        Ok(())
    }

    /// A configuration with the given friction, torso and ankles and the default control range.
    fn preset(friction: [f64; 2], torso_scale: f64, ankle_scale: [f64; 4]) -> Self {
        EnvConfig { friction, torso_scale, ankle_scale, ..EnvConfig::default() }
    }
}

/// The paper's named test configurations (environments spec, "Test presets").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    // Table 1 (meta-test of skills).
    LowFrictionBigTorso,
    AsymmetricAnkles,
    AsymmetricFrictionBigTorso,
    // Table 2 (maze).
    LowFriction,
    AsymmetricFriction,
    Difficult,
}

impl Preset {
    pub const TABLE1: [Preset; 3] =
        [Preset::LowFrictionBigTorso, Preset::AsymmetricAnkles, Preset::AsymmetricFrictionBigTorso];
    pub const TABLE2: [Preset; 3] = [Preset::LowFriction, Preset::AsymmetricFriction, Preset::Difficult];
    pub const ALL: [Preset; 6] = [
        Preset::LowFrictionBigTorso,
        Preset::AsymmetricAnkles,
        Preset::AsymmetricFrictionBigTorso,
        Preset::LowFriction,
        Preset::AsymmetricFriction,
        Preset::Difficult,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::LowFrictionBigTorso => "low_friction_big_torso",
            Preset::AsymmetricAnkles => "asymmetric_ankles",
            Preset::AsymmetricFrictionBigTorso => "asymmetric_friction_big_torso",
            Preset::LowFriction => "low_friction",
            Preset::AsymmetricFriction => "asymmetric_friction",
            Preset::Difficult => "difficult",
        }
    }

    pub fn from_name(name: &str) -> Option<Preset> {
        Preset::ALL.into_iter().find(|p| p.name() == name)
    }

    pub fn config(self) -> EnvConfig {
        match self {
            Preset::LowFrictionBigTorso => EnvConfig::preset([0.05, 0.05], 1.5, [1.0; 4]),
            Preset::AsymmetricAnkles => EnvConfig::preset([0.1, 0.1], 1.0, [0.5, 1.0, 1.0, 0.5]),
            Preset::AsymmetricFrictionBigTorso => EnvConfig::preset([0.1, 0.4], 1.5, [1.0; 4]),
            Preset::LowFriction => EnvConfig::preset([0.05, 0.05], 1.0, [1.0; 4]),
            Preset::AsymmetricFriction => EnvConfig::preset([0.1, 0.2], 1.0, [1.0; 4]),
            Preset::Difficult => EnvConfig::preset([0.1, 0.2], 1.5, [0.5, 1.5, 1.5, 0.5]),
        }
    }
}

/// The training distribution p(E): each friction axis uniform, torso and one ankle scale
/// (shared by all four legs: the paper's "symmetric across the four ankles") uniform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingDistribution {
    pub friction: [f64; 2],
    pub torso_scale: [f64; 2],
    pub ankle_scale: [f64; 2],
    pub ctrl_range: f64,
}

impl Default for TrainingDistribution {
    fn default() -> Self {
        TrainingDistribution {
            friction: [0.1, 0.8],
            torso_scale: [0.75, 1.25],
            ankle_scale: [0.75, 1.25],
            ctrl_range: 50.0,
        }
    }
}

impl TrainingDistribution {
    /// Checks that every range is ordered and every sample would be a valid [`EnvConfig`].
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, [lo, hi]) in
            [("friction", self.friction), ("torso_scale", self.torso_scale), ("ankle_scale", self.ankle_scale)]
        {
            if lo.is_nan() || hi.is_nan() || lo > hi {
                return Err(ConfigError::new(format!("{name}[0]"), lo, "must not exceed the upper bound"));
            }
        }
        let lo = EnvConfig::preset([self.friction[0]; 2], self.torso_scale[0], [self.ankle_scale[0]; 4]);
        let hi = EnvConfig::preset([self.friction[1]; 2], self.torso_scale[1], [self.ankle_scale[1]; 4]);
        EnvConfig { ctrl_range: self.ctrl_range, ..lo }.validate()?;
        EnvConfig { ctrl_range: self.ctrl_range, ..hi }.validate()
    }

    /// Draws one configuration. The draw order (mu_x, mu_y, torso, ankle) is part of the
    /// reproducibility contract: changing it changes every job's results.
    pub fn sample(&self, rng: &mut Rng) -> EnvConfig {
        let friction =
            [rng.uniform(self.friction[0], self.friction[1]), rng.uniform(self.friction[0], self.friction[1])];
        let torso_scale = rng.uniform(self.torso_scale[0], self.torso_scale[1]);
        let ankle = rng.uniform(self.ankle_scale[0], self.ankle_scale[1]);
        EnvConfig { friction, torso_scale, ankle_scale: [ankle; 4], ctrl_range: self.ctrl_range }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_named_round_trip() {
        for p in Preset::ALL {
            p.config().validate().unwrap();
            assert_eq!(Preset::from_name(p.name()), Some(p));
        }
        assert_eq!(Preset::from_name("nope"), None);
    }

    #[test]
    fn each_bad_field_is_named() {
        let ok = EnvConfig::default();
        let cases: Vec<(EnvConfig, &str)> = vec![
            (EnvConfig { friction: [f64::NAN, 1.0], ..ok }, "friction[0]"),
            (EnvConfig { friction: [1.0, -0.1], ..ok }, "friction[1]"),
            (EnvConfig { torso_scale: 0.0, ..ok }, "torso_scale"),
            (EnvConfig { torso_scale: 100.0, ..ok }, "torso_scale"),
            (EnvConfig { ankle_scale: [1.0, 1.0, f64::INFINITY, 1.0], ..ok }, "ankle_scale[2]"),
            (EnvConfig { ankle_scale: [1.0, 1.0, 1.0, -1.0], ..ok }, "ankle_scale[3]"),
            (EnvConfig { ctrl_range: 0.0, ..ok }, "ctrl_range"),
        ];
        for (config, field) in cases {
            let err = config.validate().unwrap_err();
            assert_eq!(err.field, field);
            assert!(err.to_string().contains(field), "{err}");
        }
    }

    #[test]
    fn samples_stay_in_range_and_are_seeded() {
        let dist = TrainingDistribution::default();
        dist.validate().unwrap();
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..1000 {
            let c = dist.sample(&mut a);
            assert_eq!(c, dist.sample(&mut b));
            c.validate().unwrap();
            assert!(c.friction.iter().all(|&m| (0.1..0.8).contains(&m)));
            assert!((0.75..1.25).contains(&c.torso_scale));
            assert!(c.ankle_scale.iter().all(|&s| s == c.ankle_scale[0]));
        }
    }

    #[test]
    fn unknown_fields_are_refused() {
        let err = serde_json::from_str::<EnvConfig>(
            r#"{"friction":[1,1],"torso_scale":1,"ankle_scale":[1,1,1,1],"ctrl_range":50,"gravity":3}"#,
        )
        .unwrap_err();
        assert!(err.to_string().contains("gravity"));
    }
}
