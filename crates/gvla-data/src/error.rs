//! The crate's one error type: every failure names the file and, where there is one, the
//! row and column (or the decision and field).

use std::path::PathBuf;
use thiserror::Error;

/// Everything that can go wrong reading, writing, generating or importing a dataset.
/// Each variant names the file and, where there is one, the row and column.
#[derive(Debug, Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable Parquet file: {source}")]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: arrow: {source}")]
    Arrow {
        path: PathBuf,
        source: arrow_schema::ArrowError,
    },
    #[error("{path}: {message}")]
    Schema { path: PathBuf, message: String },
    #[error("{path}: row {row}, column `{column}`: {message}")]
    Row {
        path: PathBuf,
        row: usize,
        column: String,
        message: String,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: line {line}: {message}")]
    Csv {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("image bytes: {0}")]
    ImageBytes(String),
    /// A decision that does not make a policy input (its image or history is unusable).
    #[error("decision {id}: {field}: {message}")]
    Decision {
        id: String,
        field: &'static str,
        message: String,
    },
    /// A scored-decisions table that breaks its contract (the `scored` module docs).
    #[error(transparent)]
    Scored(#[from] crate::ScoredError),
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Core(#[from] gvla_core::CoreError),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn schema(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DataError::Schema {
            path: path.into(),
            message: message.into(),
        }
    }
}
