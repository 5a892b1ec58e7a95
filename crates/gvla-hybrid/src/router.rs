//! The routing function r_phi as the runtime sees it: a score on the terminal embedding
//! and the calibrated threshold alpha of eq. 8.

/// A router scores the base policy's terminal embedding h_last^(L); a score above
/// `threshold()` sends the decision to the slow policy (eq. 8: fast where r <= alpha).
pub trait Router: Send + Sync {
    /// r_phi(I_t, l_b) in [0, 1].
    fn score(&self, embedding: &[f32]) -> Result<f32, RouterError>;
    /// The calibrated decision boundary alpha.
    fn threshold(&self) -> f32;
    /// A short name for logs and `/healthz`.
    fn name(&self) -> String;
}

#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    #[error("embedding has dimension {got}, the router expects {expected}")]
    Dimension { expected: usize, got: usize },
    #[error("router: {0}")]
    Model(String),
}
