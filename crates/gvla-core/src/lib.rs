//! Core types and math: horizons, SE(2) poses, relative waypoints, scene facts, policy context, trajectory metrics.
//!
//! Conventions (GovernorVLA §III): a decision at time t sees `H_past = 9` relative
//! waypoints `u_{t-k|t}`, k = 0..8 (index k of [`Context::history`] is `u_{t-k|t}`,
//! so index 0 is the identity), and predicts `H = 24` future waypoints
//! `u_{t+k|t}`, k = 1..24 (index k-1 of a plan). Every waypoint is
//! (Δx, Δy, Δθ) in the body frame of x_t: x forward, y left, θ counter-clockwise.

mod context;
mod error;
mod facts;
mod fallback;
mod hash;
mod horizons;
mod long_tail;
mod metrics;
mod progress;
mod resample;
mod se2;

pub use context::{Context, MAX_HISTORY_ABS};
pub use error::CoreError;
pub use facts::{
    AgentFact, EventKind, LeadFact, LightFact, LightState, Maneuver, ObstacleFact, PedestrianFact,
    SceneFacts,
};
pub use fallback::slow_or_fallback;
pub use hash::fnv1a64;
pub use horizons::Horizons;
pub use long_tail::LongTail;
pub use metrics::{ade, fde, mean, median, percentile};
pub use progress::{NoProgress, Progress, ProgressTask};
pub use resample::{sample_decisions, se2_interpolate, unwrap_angles, DecisionWindow, PoseLog};
pub use se2::{wrap_angle, Pose, Waypoint};
