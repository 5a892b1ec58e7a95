//! `HybridError`: why a hybrid decision or the hybrid's construction failed.

use gvla_governor::{GovernorError, RouterInput};
use gvla_policy::PolicyError;

/// Why a hybrid decision or the hybrid's construction failed.
#[derive(Debug, thiserror::Error)]
pub enum HybridError {
    /// The base policy failed on its own path (prefill or fast decode): there is no plan.
    #[error("base policy: {0}")]
    Base(#[source] PolicyError),
    #[error("router: {0}")]
    Router(#[from] GovernorError),
    /// The runtime has only the base policy's terminal embedding to score.
    #[error("router {router:?} reads `{}`; the runtime can score only `embedding`", .input.as_str())]
    RouterInput { router: String, input: RouterInput },
    #[error("policy {0:?} does not support slow mode on shared weights and no reasoner was given")]
    NoSlowPath(String),
    #[error("mode `latent` needs a latent tier (a latent student and tier thresholds)")]
    NoLatentTier,
    #[error("latent student {0:?} does not support its latent (slow) mode")]
    LatentCannotReason(String),
    #[error("reasoner {0:?} does not support slow mode")]
    ReasonerCannotReason(String),
    /// A batched run was asked of a hybrid that has no batch, or lost a decision.
    #[error("batching: {0}")]
    Batch(String),
}
