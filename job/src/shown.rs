//! Errors that show the offending value as the user gave it.
//!
//! A configuration's checks report a number (`ConfigError::value`); printed with `{}` an `f64`
//! such as 5e-324 becomes three hundred digits, and a refused name has no number at all (it
//! printed as `NaN`). These name the field and show the value in the form it was written.

use metahrl_core::ConfigError;
use metahrl_core::config::TestConfig;

use crate::FieldError;

/// The error of entry `i` of `list` (`table1_presets`), configuration `c`, refused with `e`.
pub(crate) fn test_config_error(list: &str, i: usize, c: &TestConfig, e: ConfigError) -> FieldError {
    let field = format!("{list}[{i}].{}", e.field);
    if e.field == "name" {
        return FieldError::new(field, format!("{:?} {}", c.name(), e.reason));
    }
    FieldError::new(field, format!("{:?} {}", e.value, e.reason))
}

/// The error of the training distribution, refused with `e`.
pub(crate) fn distribution_error(e: ConfigError) -> FieldError {
    FieldError::new(format!("training_distribution.{}", e.field), format!("{:?} {}", e.value, e.reason))
}

#[cfg(test)]
mod tests {
    use crate::JobSpec;

    fn refused(table1: serde_json::Value) -> crate::FieldError {
        let mut v: serde_json::Value = serde_json::from_str(crate::PRESETS[0].1).unwrap();
        v["table1_presets"] = table1;
        JobSpec::from_json(&v.to_string()).unwrap_err()
    }

    /// The adversarial round's `invalid name = NaN`, and tiny numbers printed in full.
    #[test]
    fn refused_values_are_shown_as_given() {
        let e = refused(
            serde_json::json!([{"name": "", "friction": [1, 1], "torso_scale": 1, "ankle_scale": [1, 1, 1, 1]}]),
        );
        assert_eq!(e.field, "table1_presets[0].name");
        assert!(e.reason.starts_with("\"\" must be"), "{e}");
        assert!(!e.to_string().contains("NaN"), "{e}");
        let e = refused(
            serde_json::json!([{"name": "a b", "friction": [1, 1], "torso_scale": 1, "ankle_scale": [1, 1, 1, 1]}]),
        );
        assert!(e.reason.starts_with("\"a b\" may hold only"), "{e}");
        let e = refused(
            serde_json::json!([{"name": "r", "friction": [-5e-324, 1], "torso_scale": 1, "ankle_scale": [1, 1, 1, 1]}]),
        );
        assert_eq!(e.field, "table1_presets[0].friction[0]");
        assert!(e.reason.starts_with("-5e-324 "), "{e}");
    }

    /// Friction 5e-324 was refused as "too large", and a torso of 1e-300 was accepted and
    /// trained on: each is refused now naming the field, the value as given, which side of the
    /// range it is on and the range.
    #[test]
    fn values_out_of_range_say_which_side_and_the_range() {
        let config = |friction: f64, torso: f64, ankle: f64| {
            serde_json::json!([{"name": "r", "friction": [friction, 1], "torso_scale": torso,
                                "ankle_scale": [1, 1, ankle, 1]}])
        };
        for (c, field, shown) in [
            (
                config(5e-324, 1.0, 1.0),
                "table1_presets[0].friction[0]",
                "5e-324 is too small (the range is 0.001 to 10)",
            ),
            (config(1.0, 1e-300, 1.0), "table1_presets[0].torso_scale", "1e-300 is too small (the range is 0.1 to 4)"),
            (
                config(1.0, 1.0, 1e-300),
                "table1_presets[0].ankle_scale[2]",
                "1e-300 is too small (the range is 0.1 to 4)",
            ),
            (config(1.0, 1.0, 5.0), "table1_presets[0].ankle_scale[2]", "5.0 is too large (the range is 0.1 to 4)"),
        ] {
            let e = refused(c);
            assert_eq!(e.field, field, "{e}");
            assert_eq!(e.reason, shown, "{e}");
        }
    }
}
