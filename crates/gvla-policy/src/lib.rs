//! Policies behind one interface: the micro VLA (candle), sanity baselines, chain-of-thought labeller, training and scoring.

mod api;

pub use api::{
    DecodeOptions, Mode, PlanOutput, Policy, PolicyError, PolicyInfo, Prefilled, StageTimings,
    TokenCounts,
};
