//! `ClosedLoopError`: why a closed-loop run could not be set up or completed.

use gvla_core::CoreError;
use gvla_data::DataError;
use gvla_hybrid::HybridError;
use gvla_policy::PolicyError;

/// Why a closed-loop run could not be set up or completed.
#[derive(Debug, thiserror::Error)]
pub enum ClosedLoopError {
    #[error("simulator: {0}")]
    Data(#[from] DataError),
    #[error("context: {0}")]
    Core(#[from] CoreError),
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
    #[error("hybrid: {0}")]
    Hybrid(#[from] HybridError),
    /// A planner returned a plan the controller cannot follow.
    #[error("plan: {0}")]
    Plan(String),
    #[error("config: {0}")]
    Config(String),
    #[error("scene {scene}, t = {t_s:.2} s: {source}")]
    Decision {
        scene: usize,
        t_s: f64,
        #[source]
        source: Box<ClosedLoopError>,
    },
    #[error("report: {0}")]
    Report(String),
}
