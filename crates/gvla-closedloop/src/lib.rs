//! Closed-loop evaluation: the policy drives the simulator's ego through a tracking controller, thinking costs time, NAVSIM-style scores per scene with bootstrap intervals.
//!
//! The built-in generator's scene `i` under a seed ([`gvla_data::SceneDriver`]) is driven
//! by a [`Planner`] instead of the expert: every stride the planner sees the rendered
//! front view and the ego's own closed-loop history, its waypoints are tracked by the
//! [`Controller`] (pure pursuit and a speed profile under actuator limits), and its plan
//! takes effect only after its latency ([`LoopConfig`]). Traffic and the scene's long-tail
//! event react to the ego as in open loop. [`run_closed_loop`] runs every strategy on the
//! same scenes and scores them ([`metrics`]); docs/closed-loop.md defines the scores.

mod controller;
mod engine;
mod error;
mod extras;
pub mod metrics;
mod planner;
mod report;
mod run;
pub mod sweep;

pub use controller::{Controller, ControllerConfig, TimedPlan};
pub use engine::{
    decision_clock, run_expert, run_policy, run_recorded, DecisionRecord, LatencyModel, LoopConfig,
    Recording, Sample, SceneRun,
};
pub use error::ClosedLoopError;
pub use extras::{CurveRow, ReplayRun, ReplayScene};
pub use metrics::{score_scene, SceneScores};
pub use planner::{
    ExpertReplay, FastPolicy, Hybrid, PlanRequest, Planned, Planner, RandomRoute, Tier,
};
pub use report::{
    markdown, write_report, ClosedLoopReport, EventRow, ReplayCheck, Stat, StrategyResult,
    REPORT_JSON, REPORT_MD, SCORES,
};
pub use run::{run_closed_loop, ClosedLoopConfig, Policies, StrategyKey};
