//! Routing evaluation: every strategy of Table I on a scored-decision table, metrics, reports and plots.

mod config;
mod error;
mod evaluate;
mod plots;
mod report;
mod routers;
mod strategy;

pub use config::{EvalConfig, RoutedLatency};
pub use error::EvalError;
pub use evaluate::evaluate;
pub use report::{EvalReport, ScatterPoint};
pub use strategy::{strategy_metrics, LatencyRule, RouterMetrics, StrategyMetrics};
