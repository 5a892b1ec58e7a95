//! `GovernorError`: why fitting, calibrating, scoring, saving or loading a router failed.

use std::path::PathBuf;

/// Why training, calibrating, scoring, saving or loading a router failed.
#[derive(Debug, thiserror::Error)]
pub enum GovernorError {
    #[error("empty input: {what}")]
    Empty { what: String },
    #[error(
        "row {row} (decision `{decision_id}`): embedding has length {len}, expected {expected}"
    )]
    Dimension {
        row: usize,
        decision_id: String,
        len: usize,
        expected: usize,
    },
    #[error("row {row} (decision `{decision_id}`): no `{input}`, which the router reads")]
    MissingInput {
        row: usize,
        decision_id: String,
        input: &'static str,
    },
    #[error("embedding has dimension {len}, the router expects {expected}")]
    InputDim { len: usize, expected: usize },
    #[error("{what}: needs both classes, found {positives} positives and {negatives} negatives")]
    OneClass {
        what: String,
        positives: usize,
        negatives: usize,
    },
    #[error("invalid setting `{field}`: {problem}")]
    Config {
        field: &'static str,
        problem: String,
    },
    #[error("scores and labels differ in length ({scores} vs {labels})")]
    Length { scores: usize, labels: usize },
    #[error("score {index} is {value} (must be finite)")]
    NonFinite { index: usize, value: f64 },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {problem}")]
    Artifact { path: PathBuf, problem: String },
    /// Boxed: a `DataError` is several times larger than every other variant.
    #[error(transparent)]
    Data(Box<gvla_data::DataError>),
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
}

impl From<gvla_data::DataError> for GovernorError {
    fn from(e: gvla_data::DataError) -> Self {
        Self::Data(Box::new(e))
    }
}
