//! Wire messages to domain types and back. Every conversion from the wire validates: a field
//! that is missing, of the wrong length or out of range is a [`WireError`] naming it, so a
//! service can answer `InvalidArgument` with a message a user can act on.

use metahrl_core::EnvConfig;

use crate::pb;

/// A message that does not describe a valid domain value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct WireError {
    /// Dotted path of the offending field, e.g. `env.ankle_scale`.
    pub field: String,
    pub reason: String,
}

impl WireError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        WireError { field: field.into(), reason: reason.into() }
    }

    /// The same error one message further out: `ankle_scale` inside `env` becomes `env.ankle_scale`.
    pub fn within(self, parent: &str) -> Self {
        WireError { field: format!("{parent}.{}", self.field), reason: self.reason }
    }
}

fn fixed<const N: usize>(field: &str, v: &[f64]) -> Result<[f64; N], WireError> {
    v.try_into().map_err(|_| WireError::new(field, format!("expected {N} values, got {}", v.len())))
}

impl TryFrom<&pb::EnvConfig> for EnvConfig {
    type Error = WireError;

    fn try_from(m: &pb::EnvConfig) -> Result<Self, WireError> {
        let config = EnvConfig {
            friction: fixed("friction", &m.friction)?,
            torso_scale: m.torso_scale,
            ankle_scale: fixed("ankle_scale", &m.ankle_scale)?,
            ctrl_range: m.ctrl_range,
        };
        config.validate().map_err(|e| WireError::new(e.field.clone(), e.to_string()))?;
        Ok(config)
    }
}

impl From<&EnvConfig> for pb::EnvConfig {
    fn from(c: &EnvConfig) -> Self {
        pb::EnvConfig {
            friction: c.friction.to_vec(),
            torso_scale: c.torso_scale,
            ankle_scale: c.ankle_scale.to_vec(),
            ctrl_range: c.ctrl_range,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_core::config::Preset;

    #[test]
    fn env_config_round_trips() {
        for p in Preset::ALL {
            let c = p.config();
            assert_eq!(EnvConfig::try_from(&pb::EnvConfig::from(&c)).unwrap(), c);
        }
    }

    #[test]
    fn bad_env_config_names_the_field() {
        let mut m = pb::EnvConfig::from(&EnvConfig::default());
        m.ankle_scale.pop();
        assert_eq!(EnvConfig::try_from(&m).unwrap_err().field, "ankle_scale");
        let mut m = pb::EnvConfig::from(&EnvConfig::default());
        m.friction[1] = -1.0;
        let err = EnvConfig::try_from(&m).unwrap_err().within("env");
        assert_eq!(err.field, "env.friction[1]");
    }
}
