//! Errors of the change tests.

use mapdelta_detect::DetectError;

/// What can go wrong in the change tests. Each variant names the offending value.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum ChangeError {
    /// A configuration value is out of its valid range.
    #[error("invalid config: {field} = {value} ({reason})")]
    InvalidConfig {
        /// Field name, e.g. `RegionConfig::eps_px`.
        field: &'static str,
        /// The rejected value, formatted.
        value: String,
        /// What the valid range is.
        reason: &'static str,
    },
    /// The detection inputs are inconsistent (e.g. features and descriptors not aligned).
    #[error(transparent)]
    Detect(#[from] DetectError),
}
