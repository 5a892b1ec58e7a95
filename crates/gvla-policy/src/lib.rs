//! Policies behind one interface: the micro VLA (candle), sanity baselines, chain-of-thought labeller, training and scoring.

mod api;
mod baselines;
mod io;

pub use api::{
    BatchPlan, DecodeOptions, Mode, PlanOutput, Policy, PolicyError, PolicyInfo, Prefilled,
    StageTimings, TokenCounts,
};
pub use baselines::{constant_velocity, ConstantVelocity, MeanTrajectory, MeanTrajectoryModel};
