//! Range checks shared by the configs' `validate()`: each names the field and its value.

use crate::ChangeError;

/// `field` = `value` is outside its valid range, described by `reason`.
pub(crate) fn invalid(
    field: &'static str,
    value: impl ToString,
    reason: &'static str,
) -> ChangeError {
    ChangeError::InvalidConfig {
        field,
        value: value.to_string(),
        reason,
    }
}

/// `v` must be finite and > 0.
pub(crate) fn positive(field: &'static str, v: f64) -> Result<(), ChangeError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, v, "must be finite and > 0"))
    }
}

/// `v` must be finite and >= 0.
pub(crate) fn non_negative(field: &'static str, v: f64) -> Result<(), ChangeError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(field, v, "must be finite and >= 0"))
    }
}

/// A count that must be at least 1.
pub(crate) fn at_least_one(field: &'static str, n: usize) -> Result<(), ChangeError> {
    if n >= 1 {
        Ok(())
    } else {
        Err(invalid(field, n, "must be >= 1"))
    }
}
