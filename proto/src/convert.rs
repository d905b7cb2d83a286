//! Wire messages to domain types and back. Every conversion from the wire validates: a field
//! that is missing, of the wrong length or out of range is a [`FieldError`] naming it, so a
//! service can answer `InvalidArgument` with a message a user can act on.

use metahrl_core::EnvConfig;

use crate::pb;

pub use metahrl_job::FieldError;

fn fixed<const N: usize>(field: &str, v: &[f64]) -> Result<[f64; N], FieldError> {
    v.try_into().map_err(|_| FieldError::new(field, format!("expected {N} values, got {}", v.len())))
}

impl TryFrom<&pb::EnvConfig> for EnvConfig {
    type Error = FieldError;

    fn try_from(m: &pb::EnvConfig) -> Result<Self, FieldError> {
        let config = EnvConfig {
            friction: fixed("friction", &m.friction)?,
            torso_scale: m.torso_scale,
            ankle_scale: fixed("ankle_scale", &m.ankle_scale)?,
            ctrl_range: m.ctrl_range,
        };
        config.validate().map_err(|e| FieldError::new(e.field.clone(), e.to_string()))?;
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

/// A maze in its job-file JSON form (`{"layout": "maze1", "cell_size": 2.0}`), as a protobuf
/// `Value`.
pub fn maze_value(m: &metahrl_core::maze::MazeSpec) -> prost_types::Value {
    json_to_value(&serde_json::to_value(m).expect("a maze spec is plain data and always serialises"))
}

/// The maze in `v` (absent: the default), parsed strictly and validated; errors name
/// `field.layout.grid[2]` and the like.
pub fn maze_from_value(
    field: &str,
    v: Option<&prost_types::Value>,
) -> Result<metahrl_core::maze::MazeSpec, FieldError> {
    let Some(v) = v else { return Ok(metahrl_core::maze::MazeSpec::default()) };
    if let Some((at, x)) = non_finite(v) {
        return Err(non_finite_error(format!("{field}{at}"), x));
    }
    let json = value_to_json(v);
    let spec: metahrl_core::maze::MazeSpec = serde_path_to_error::deserialize(json).map_err(|e| {
        let path = e.path().to_string();
        let at = if path == "." { field.to_owned() } else { format!("{field}.{path}") };
        FieldError::new(at, e.into_inner().to_string())
    })?;
    spec.validate().map_err(|e| FieldError::new(format!("{field}.{}", e.field), e.reason))?;
    Ok(spec)
}

/// The first number in `v` that JSON cannot hold (NaN or an infinity), with its path below `v`
/// (`.friction[1]`; empty for `v` itself). A protobuf `Value` holds any double and JSON only
/// finite ones, so [`value_to_json`] makes such a number `null`, and the field was refused as
/// "invalid type: null", a value the user never sent; callers refuse it first, as it was sent.
pub fn non_finite(v: &prost_types::Value) -> Option<(String, f64)> {
    use prost_types::value::Kind;
    match &v.kind {
        Some(Kind::NumberValue(x)) if !x.is_finite() => Some((String::new(), *x)),
        Some(Kind::StructValue(s)) => non_finite_in_struct(s),
        Some(Kind::ListValue(l)) => {
            l.values.iter().enumerate().find_map(|(i, v)| non_finite(v).map(|(at, x)| (format!("[{i}]{at}"), x)))
        }
        _ => None,
    }
}

/// [`non_finite`] of a `Struct`, its fields in key order.
pub fn non_finite_in_struct(s: &prost_types::Struct) -> Option<(String, f64)> {
    s.fields.iter().find_map(|(k, v)| non_finite(v).map(|(at, x)| (format!(".{k}{at}"), x)))
}

/// The refusal of a number [`non_finite`] found at `field` (`NaN`, `inf` or `-inf`, as Rust
/// and most JSON writers that allow them spell them).
pub fn non_finite_error(field: String, x: f64) -> FieldError {
    FieldError::new(field, format!("{x} is not a finite number (JSON has no NaN or infinity)"))
}

/// A `google.protobuf.Struct` (what grpcurl makes of a JSON object) as JSON. Protobuf has one
/// number type, so an integral number becomes a JSON integer: `10` must stay a valid count.
pub fn struct_to_json(s: &prost_types::Struct) -> serde_json::Value {
    serde_json::Value::Object(s.fields.iter().map(|(k, v)| (k.clone(), value_to_json(v))).collect())
}

pub fn value_to_json(v: &prost_types::Value) -> serde_json::Value {
    use prost_types::value::Kind;
    match &v.kind {
        None | Some(Kind::NullValue(_)) => serde_json::Value::Null,
        Some(Kind::BoolValue(b)) => (*b).into(),
        Some(Kind::StringValue(s)) => s.clone().into(),
        Some(Kind::NumberValue(x)) => {
            // Exactly representable integers (|x| < 2^53) only; anything else stays a float.
            if x.fract() == 0.0 && x.abs() < 9.0e15 {
                if *x >= 0.0 { (*x as u64).into() } else { (*x as i64).into() }
            } else {
                serde_json::Number::from_f64(*x).map_or(serde_json::Value::Null, serde_json::Value::Number)
            }
        }
        Some(Kind::StructValue(s)) => struct_to_json(s),
        Some(Kind::ListValue(l)) => l.values.iter().map(value_to_json).collect(),
    }
}

/// JSON as a `google.protobuf.Struct` (an object; anything else becomes an empty Struct).
pub fn json_to_struct(v: &serde_json::Value) -> prost_types::Struct {
    match v {
        serde_json::Value::Object(m) => {
            prost_types::Struct { fields: m.iter().map(|(k, v)| (k.clone(), json_to_value(v))).collect() }
        }
        _ => prost_types::Struct::default(),
    }
}

pub fn json_to_value(v: &serde_json::Value) -> prost_types::Value {
    use prost_types::value::Kind;
    let kind = match v {
        serde_json::Value::Null => Kind::NullValue(0),
        serde_json::Value::Bool(b) => Kind::BoolValue(*b),
        serde_json::Value::Number(n) => Kind::NumberValue(n.as_f64().unwrap_or(f64::NAN)),
        serde_json::Value::String(s) => Kind::StringValue(s.clone()),
        serde_json::Value::Array(a) => {
            Kind::ListValue(prost_types::ListValue { values: a.iter().map(json_to_value).collect() })
        }
        serde_json::Value::Object(_) => Kind::StructValue(json_to_struct(v)),
    };
    prost_types::Value { kind: Some(kind) }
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
