//! Typed failures of a remote engine. They reach callers as `PolicyError::Remote` with
//! this error as the source (downcast to tell them apart).

use gvla_policy::PolicyError;

#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    /// The engine answered with an error status; `message` is taken from its error body
    /// (`error.message`, `message`, `detail` or the raw text).
    #[error("{url}: HTTP {status}: {message}")]
    Http {
        url: String,
        status: u16,
        message: String,
    },
    #[error("{url}: no answer within {timeout_ms} ms, {attempts} attempt(s)")]
    Timeout {
        url: String,
        timeout_ms: u64,
        attempts: u32,
    },
    #[error("{url}: {reason}, {attempts} attempt(s)")]
    Transport {
        url: String,
        reason: String,
        attempts: u32,
    },
    #[error("{url}: malformed response body: {reason}")]
    Malformed { url: String, reason: String },
    #[error("{url}: the answer holds no hidden state h_last ({hint})")]
    MissingHiddenState { url: String, hint: &'static str },
    #[error("remote policy {spec:?}: {reason}")]
    Spec { spec: String, reason: String },
    #[error("remote config {path}: {reason}")]
    Config { path: String, reason: String },
}

impl From<RemoteError> for PolicyError {
    fn from(e: RemoteError) -> Self {
        PolicyError::Remote(Box::new(e))
    }
}

/// The typed remote error behind a `PolicyError`, where it is one.
pub fn remote_error(e: &PolicyError) -> Option<&RemoteError> {
    match e {
        PolicyError::Remote(source) => source.downcast_ref::<RemoteError>(),
        _ => None,
    }
}
