//! `EvalError`: why an evaluation could not run or be written.

use std::path::PathBuf;

/// Why an evaluation could not run or be written.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("empty {what} table")]
    Empty { what: &'static str },
    #[error("{table} table, row {row} (decision `{decision_id}`): {column} is null, but strategy `{strategy}` needs it")]
    MissingSlow {
        table: &'static str,
        row: usize,
        decision_id: String,
        column: &'static str,
        strategy: String,
    },
    #[error("{table} table, row {row} (decision `{decision_id}`): embedding length {len}, the governor expects {expected}")]
    Dimension {
        table: &'static str,
        row: usize,
        decision_id: String,
        len: usize,
        expected: usize,
    },
    #[error("the {calibration} table shares {shared} scene(s) with the test table (e.g. `{scene_id}`); calibration and test scenes must be disjoint")]
    Overlap {
        calibration: &'static str,
        shared: usize,
        scene_id: String,
    },
    #[error("invalid setting `{field}`: {problem}")]
    Config {
        field: &'static str,
        problem: String,
    },
    #[error("{strategy}: {source}")]
    Router {
        strategy: String,
        source: gvla_governor::GovernorError,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: plot: {problem}")]
    Plot { path: PathBuf, problem: String },
}
