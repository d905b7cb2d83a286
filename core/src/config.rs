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
/// Smallest accepted size multiplier: a tenth of the nominal torso or ankle is already far
/// from any ant the paper varies (its smallest is 0.5), and below it MuJoCo still compiles a
/// torso of 1e-300 and trains on a model with no body to speak of, so the job "succeeded" on
/// nothing.
pub const MIN_SCALE: f64 = 0.1;
/// Largest accepted friction coefficient.
pub const MAX_FRICTION: f64 = 10.0;
/// Smallest accepted friction coefficient: the paper's lowest is 0.05, and MuJoCo refuses a
/// friction under its `mjMINVAL` (1e-15) only when the model is compiled, after a job's skills
/// have trained.
pub const MIN_FRICTION: f64 = 0.001;
/// Largest accepted actuator control range.
pub const MAX_CTRL_RANGE: f64 = 1000.0;
/// Smallest accepted actuator control range: below it the ant cannot lift itself.
pub const MIN_CTRL_RANGE: f64 = 0.1;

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

/// A rejected configuration value; `field` names it as a user would write it, `reason` says
/// what is wrong with it and, for a number, the range it must lie in.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid {field} = {value}: {reason}")]
pub struct ConfigError {
    pub field: String,
    pub value: f64,
    pub reason: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, value: f64, reason: impl Into<String>) -> Self {
        ConfigError { field: field.into(), value, reason: reason.into() }
    }
}

/// `value` within `[lo, hi]`; the refusal says which side it is on and the whole range, so a
/// value such as 5e-324 is told "too small", never "too large".
fn check_range(field: String, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    let range = format!("(the range is {lo} to {hi})");
    if !value.is_finite() {
        return Err(ConfigError::new(field, value, format!("must be finite {range}")));
    }
    if value < lo {
        return Err(ConfigError::new(field, value, format!("is too small {range}")));
    }
    if value > hi {
        return Err(ConfigError::new(field, value, format!("is too large {range}")));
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
            check_range(format!("friction[{i}]"), mu, MIN_FRICTION, MAX_FRICTION)?;
        }
        check_range("torso_scale".into(), self.torso_scale, MIN_SCALE, MAX_SCALE)?;
        for (i, &a) in self.ankle_scale.iter().enumerate() {
            check_range(format!("ankle_scale[{i}]"), a, MIN_SCALE, MAX_SCALE)?;
        }
        check_range("ctrl_range".into(), self.ctrl_range, MIN_CTRL_RANGE, MAX_CTRL_RANGE)?;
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

/// A `[lo, hi]` range of a uniform draw.
pub type Range = [f64; 2];

/// The friction ranges of p(E): one range both axes draw from (independently: the paper's
/// default), or one range per axis (`[[x_lo, x_hi], [y_lo, y_hi]]`), as the anisotropic test
/// presets are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum FrictionRange {
    Shared(Range),
    PerAxis([Range; 2]),
}

/// The ankle ranges of p(E): one draw shared by all four legs (the paper's "symmetric across
/// the four ankles"), or one range and one draw per leg, in leg order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum AnkleRange {
    Shared(Range),
    PerLeg([Range; 4]),
}

impl FrictionRange {
    /// The range of axis `i` (0 = x, 1 = y).
    pub fn axis(&self, i: usize) -> Range {
        match self {
            FrictionRange::Shared(r) => *r,
            FrictionRange::PerAxis(r) => r[i],
        }
    }
}

impl AnkleRange {
    /// The range of leg `i` (leg order).
    pub fn leg(&self, i: usize) -> Range {
        match self {
            AnkleRange::Shared(r) => *r,
            AnkleRange::PerLeg(r) => r[i],
        }
    }
}

/// The training distribution p(E): each friction axis, the torso and the ankles uniform over
/// their ranges.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingDistribution {
    pub friction: FrictionRange,
    pub torso_scale: Range,
    pub ankle_scale: AnkleRange,
    pub ctrl_range: f64,
}

impl Default for TrainingDistribution {
    fn default() -> Self {
        TrainingDistribution {
            friction: FrictionRange::Shared([0.1, 0.8]),
            torso_scale: [0.75, 1.25],
            ankle_scale: AnkleRange::Shared([0.75, 1.25]),
            ctrl_range: 50.0,
        }
    }
}

impl TrainingDistribution {
    /// Checks that every range is ordered and every sample would be a valid [`EnvConfig`]; the
    /// error names the range (`friction[1][0]` is the lower bound of the y axis's own range).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut ranges = Vec::new();
        match self.friction {
            FrictionRange::Shared(r) => ranges.push(("friction".to_owned(), r)),
            FrictionRange::PerAxis(r) => ranges.extend((0..2).map(|i| (format!("friction[{i}]"), r[i]))),
        }
        ranges.push(("torso_scale".to_owned(), self.torso_scale));
        match self.ankle_scale {
            AnkleRange::Shared(r) => ranges.push(("ankle_scale".to_owned(), r)),
            AnkleRange::PerLeg(r) => ranges.extend((0..4).map(|i| (format!("ankle_scale[{i}]"), r[i]))),
        }
        for (name, [lo, hi]) in ranges {
            if lo.is_nan() || hi.is_nan() || lo > hi {
                return Err(ConfigError::new(format!("{name}[0]"), lo, "must not exceed the upper bound"));
            }
        }
        let end = |k: usize| EnvConfig {
            friction: [self.friction.axis(0)[k], self.friction.axis(1)[k]],
            torso_scale: self.torso_scale[k],
            ankle_scale: [0, 1, 2, 3].map(|i| self.ankle_scale.leg(i)[k]),
            ctrl_range: self.ctrl_range,
        };
        end(0).validate()?;
        end(1).validate()
    }

    /// Draws one configuration. The draw order (mu_x, mu_y, torso, then one ankle draw shared
    /// by the legs or one per leg in leg order) is part of the reproducibility contract:
    /// changing it changes every job's results.
    pub fn sample(&self, rng: &mut Rng) -> EnvConfig {
        let uniform = |rng: &mut Rng, [lo, hi]: Range| rng.uniform(lo, hi);
        let friction = [uniform(rng, self.friction.axis(0)), uniform(rng, self.friction.axis(1))];
        let torso_scale = uniform(rng, self.torso_scale);
        let ankle_scale = match self.ankle_scale {
            AnkleRange::Shared(r) => [uniform(rng, r); 4],
            AnkleRange::PerLeg(r) => {
                let mut a = [0.0; 4];
                for (a, r) in a.iter_mut().zip(r) {
                    *a = uniform(rng, r);
                }
                a
            }
        };
        EnvConfig { friction, torso_scale, ankle_scale, ctrl_range: self.ctrl_range }
    }
}

/// Longest name of a user's own configuration (it names report rows and directories).
pub const MAX_CONFIG_NAME_LEN: usize = 64;

/// A configuration a job tests on (Table 1's meta-test, Table 2's maze): one of the paper's
/// presets, or a user's own body and floor under a name of theirs.
///
/// In JSON a preset is its name (`"low_friction"`) and an inline configuration an object
/// (`{"name": "my_robot", "friction": [0.6, 0.2], "torso_scale": 0.9, "ankle_scale": [1, 1,
/// 1, 0.5]}`, `ctrl_range` optional, default 50), so job files that name presets read and
/// serialise exactly as before. Deserialising checks shapes only; [`TestConfig::validate`]
/// checks the name and the values.
#[derive(Debug, Clone, PartialEq)]
pub struct TestConfig {
    name: String,
    config: EnvConfig,
    preset: Option<Preset>,
}

impl From<Preset> for TestConfig {
    fn from(p: Preset) -> Self {
        TestConfig { name: p.name().to_owned(), config: p.config(), preset: Some(p) }
    }
}

impl TestConfig {
    /// A user's configuration named `name`; see [`TestConfig::validate`].
    pub fn custom(name: impl Into<String>, config: EnvConfig) -> Result<Self, ConfigError> {
        let c = TestConfig { name: name.into(), config, preset: None };
        c.validate()?;
        Ok(c)
    }

    /// The name reports and directories use: the preset's, or the user's.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn config(&self) -> EnvConfig {
        self.config
    }

    /// The paper's preset this is, if it is one (the paper's numbers exist only for those).
    pub fn preset(&self) -> Option<Preset> {
        self.preset
    }

    /// A user's name: 1 to 64 of `a-z A-Z 0-9 _ - .`, not only dots (it becomes a directory
    /// name), and not a preset's name (a row named `difficult` must be the paper's
    /// `difficult`). The values as [`EnvConfig::validate`] checks them; errors name the field
    /// (`name`, `ankle_scale[3]`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.preset.is_some() {
            return Ok(());
        }
        let n = &self.name;
        let bad = |reason: &str| Err(ConfigError::new("name", f64::NAN, reason));
        if n.is_empty() || n.len() > MAX_CONFIG_NAME_LEN {
            return bad("must be 1 to 64 characters");
        }
        if !n.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c)) || n.chars().all(|c| c == '.') {
            return bad("may hold only letters, digits, '_', '-' and '.'");
        }
        if Preset::from_name(n).is_some() {
            return bad("is a preset's name: name the preset alone, or give your configuration another name");
        }
        self.config.validate()
    }

    /// A number that identifies this configuration in seeds: a preset's position in
    /// [`Preset::ALL`] (as before inline configurations existed, so preset units keep their
    /// seeds), or for a user's configuration a hash of its name and values with the top bit
    /// set, so it never equals a preset's and two different configurations seed differently.
    pub fn seed_code(&self) -> u64 {
        match self.preset {
            Some(p) => Preset::ALL.iter().position(|&q| q == p).expect("Preset::ALL lists every preset") as u64,
            None => {
                use sha2::Digest as _;
                let mut h = sha2::Sha256::new();
                h.update(self.name.as_bytes());
                for v in self.values() {
                    h.update(v.to_le_bytes());
                }
                let d = h.finalize();
                u64::from_le_bytes(d[..8].try_into().expect("a SHA-256 has 32 bytes")) | (1 << 63)
            }
        }
    }

    fn values(&self) -> [f64; 8] {
        let c = &self.config;
        let [f0, f1] = c.friction;
        let [a0, a1, a2, a3] = c.ankle_scale;
        [f0, f1, c.torso_scale, a0, a1, a2, a3, c.ctrl_range]
    }
}

/// The JSON object of a user's configuration.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Inline {
    name: String,
    friction: [f64; 2],
    torso_scale: f64,
    ankle_scale: [f64; 4],
    #[serde(default = "default_ctrl_range")]
    ctrl_range: f64,
}

fn default_ctrl_range() -> f64 {
    EnvConfig::default().ctrl_range
}

impl Serialize for TestConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self.preset {
            Some(p) => s.serialize_str(p.name()),
            None => {
                let c = &self.config;
                Inline {
                    name: self.name.clone(),
                    friction: c.friction,
                    torso_scale: c.torso_scale,
                    ankle_scale: c.ankle_scale,
                    ctrl_range: c.ctrl_range,
                }
                .serialize(s)
            }
        }
    }
}

impl<'de> Deserialize<'de> for TestConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = TestConfig;

            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a preset name or an inline configuration {name, friction, torso_scale, ankle_scale}")
            }

            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<TestConfig, E> {
                Preset::from_name(v).map(TestConfig::from).ok_or_else(|| {
                    let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
                    E::custom(format!("unknown preset `{v}` (known: {}; or an inline configuration)", names.join(", ")))
                })
            }

            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<TestConfig, A::Error> {
                let i = Inline::deserialize(serde::de::value::MapAccessDeserializer::new(map))?;
                let config = EnvConfig {
                    friction: i.friction,
                    torso_scale: i.torso_scale,
                    ankle_scale: i.ankle_scale,
                    ctrl_range: i.ctrl_range,
                };
                Ok(TestConfig { name: i.name, config, preset: None })
            }
        }
        d.deserialize_any(Visitor)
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
    fn shared_ranges_keep_their_json_and_their_draws() {
        let dist = TrainingDistribution::default();
        let json = serde_json::to_string(&dist).unwrap();
        assert_eq!(
            json,
            r#"{"friction":[0.1,0.8],"torso_scale":[0.75,1.25],"ankle_scale":[0.75,1.25],"ctrl_range":50.0}"#
        );
        assert_eq!(serde_json::from_str::<TrainingDistribution>(&json).unwrap(), dist);
        // The same draws as before ranges could be per axis: mu_x, mu_y, torso, one ankle.
        let mut rng = Rng::new(11);
        let c = dist.sample(&mut rng);
        let mut r = Rng::new(11);
        let (fx, fy, t, a) = (r.uniform(0.1, 0.8), r.uniform(0.1, 0.8), r.uniform(0.75, 1.25), r.uniform(0.75, 1.25));
        assert_eq!(c, EnvConfig { friction: [fx, fy], torso_scale: t, ankle_scale: [a; 4], ctrl_range: 50.0 });
    }

    #[test]
    fn per_axis_and_per_leg_ranges_draw_each_from_its_own() {
        let text = r#"{"friction":[[0.5,0.6],[0.05,0.1]],"ankle_scale":[[0.5,0.6],[1,1],[1,1],[1.4,1.5]]}"#;
        let dist: TrainingDistribution = serde_json::from_str(text).unwrap();
        dist.validate().unwrap();
        let mut rng = Rng::new(3);
        for _ in 0..200 {
            let c = dist.sample(&mut rng);
            assert!((0.5..0.6).contains(&c.friction[0]) && (0.05..0.1).contains(&c.friction[1]), "{c:?}");
            assert!((0.5..0.6).contains(&c.ankle_scale[0]) && (1.4..1.5).contains(&c.ankle_scale[3]), "{c:?}");
            assert_eq!(c.ankle_scale[1], 1.0);
        }
        let bad: TrainingDistribution = serde_json::from_str(r#"{"friction":[[0.5,0.6],[0.2,0.1]]}"#).unwrap();
        assert_eq!(bad.validate().unwrap_err().field, "friction[1][0]");
        let bad: TrainingDistribution = serde_json::from_str(r#"{"ankle_scale":[[1,1],[1,1],[1,1],[0,1]]}"#).unwrap();
        assert_eq!(bad.validate().unwrap_err().field, "ankle_scale[3]");
    }

    #[test]
    fn test_configs_are_presets_by_name_or_inline_objects() {
        let presets: Vec<TestConfig> = serde_json::from_str(r#"["low_friction", "difficult"]"#).unwrap();
        assert_eq!(presets, vec![TestConfig::from(Preset::LowFriction), TestConfig::from(Preset::Difficult)]);
        assert_eq!(serde_json::to_string(&presets).unwrap(), r#"["low_friction","difficult"]"#);
        let mine: TestConfig = serde_json::from_str(
            r#"{"name": "my_robot", "friction": [0.6, 0.2], "torso_scale": 0.9, "ankle_scale": [1, 1, 1, 0.5]}"#,
        )
        .unwrap();
        mine.validate().unwrap();
        assert_eq!(mine.name(), "my_robot");
        assert_eq!(mine.preset(), None);
        assert_eq!(mine.config().ctrl_range, 50.0);
        let back: TestConfig = serde_json::from_str(&serde_json::to_string(&mine).unwrap()).unwrap();
        assert_eq!(back, mine);
        assert!(mine.seed_code() >= 1 << 63);
        assert_eq!(TestConfig::from(Preset::Difficult).seed_code(), 5);
        let other = TestConfig::custom("my_robot", EnvConfig { torso_scale: 1.0, ..mine.config() }).unwrap();
        assert_ne!(other.seed_code(), mine.seed_code());
        assert!(serde_json::from_str::<TestConfig>(r#""nope""#).unwrap_err().to_string().contains("unknown preset"));
        let err = serde_json::from_str::<TestConfig>(
            r#"{"name":"a","friction":[1,1],"torso_scale":1,"ankle_scale":[1,1,1]}"#,
        )
        .unwrap_err();
        assert!(err.to_string().contains("length 3"), "{err}");
        for (name, config, field) in [
            ("", EnvConfig::default(), "name"),
            ("a/b", EnvConfig::default(), "name"),
            ("..", EnvConfig::default(), "name"),
            ("difficult", EnvConfig::default(), "name"),
            ("ok", EnvConfig { ankle_scale: [1.0, 1.0, 1.0, 0.0], ..EnvConfig::default() }, "ankle_scale[3]"),
        ] {
            assert_eq!(TestConfig::custom(name, config).unwrap_err().field, field, "{name}");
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
