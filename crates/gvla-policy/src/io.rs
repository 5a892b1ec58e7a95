//! File errors of the policy crate, and its door to the workspace's one atomic writer
//! (`gvla_data::write_atomic`: temp file, fsync, 0644, rename, directory fsync).

use crate::api::PolicyError;
use gvla_data::DataError;
use std::path::Path;

pub(crate) fn io_err(path: &Path, source: std::io::Error) -> PolicyError {
    PolicyError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// [`gvla_data::write_atomic`], its error as a [`PolicyError`] naming `path`.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PolicyError> {
    gvla_data::write_atomic(path, bytes).map_err(|e| data_err(path, e))
}

/// A [`DataError`] from reading or writing `path` as a [`PolicyError`] (its message names
/// the file).
pub(crate) fn data_err(path: &Path, e: DataError) -> PolicyError {
    match e {
        DataError::Io { path, source } => io_err(&path, source),
        other => io_err(path, std::io::Error::other(other)),
    }
}
