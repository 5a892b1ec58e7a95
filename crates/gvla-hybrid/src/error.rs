use crate::router::RouterError;
use gvla_policy::PolicyError;

#[derive(Debug, thiserror::Error)]
pub enum HybridError {
    /// The base policy failed on its own path (prefill or fast decode): there is no plan.
    #[error("base policy: {0}")]
    Base(#[source] PolicyError),
    #[error("governor: {0}")]
    Router(#[from] RouterError),
    #[error("policy {0:?} does not support slow mode on shared weights and no reasoner was given")]
    NoSlowPath(String),
    #[error("reasoner {0:?} does not support slow mode")]
    ReasonerCannotReason(String),
}
