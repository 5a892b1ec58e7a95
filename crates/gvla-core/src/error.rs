//! The crate's error type: a value that breaks a core invariant.

use thiserror::Error;

/// Errors raised when a value does not satisfy the core invariants.
#[derive(Debug, Error)]
pub enum CoreError {
    #[error("{field}: expected {expected} waypoints, got {got}")]
    WrongLength {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field}: non-finite value at index {index}")]
    NonFinite { field: &'static str, index: usize },
    #[error("{field}: value at index {index} is beyond ±{bound}")]
    OutOfRange {
        field: &'static str,
        index: usize,
        bound: f64,
    },
    #[error("invalid horizons: {0}")]
    Horizons(String),
    #[error("image: {0}")]
    Image(String),
    #[error("pose log sample {index}: {message}")]
    Log { index: usize, message: String },
}
