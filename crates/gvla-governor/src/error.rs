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
    #[error("embedding has length {len}, the governor expects {expected}")]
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
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
}
