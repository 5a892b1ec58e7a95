//! Routing evaluation: every strategy of Table I on a scored-decision table, metrics, reports and plots.

mod bootstrap;
mod calibration;
mod checks;
mod config;
mod cost;
mod error;
mod evaluate;
mod plots;
mod report;
mod strategy;
mod stream;
mod table;
mod tiers;

pub use bootstrap::BootstrapInfo;
pub use calibration::{calibrate_latency_budget, check_disjoint, CalibrationData};
pub use config::{EvalConfig, RoutedLatency};
pub use cost::router_cost_ms;
pub use error::EvalError;
pub use evaluate::evaluate;
pub use report::{EvalReport, ScatterPoint, TableSize, TIERS_FILE};
pub use strategy::{
    strategy_metrics, tier_metrics, Interval, LatencyRule, RouterMetrics, StrategyKey,
    StrategyMetrics,
};
pub use stream::{evaluate_streamed, EmbeddingSources};
pub use tiers::{calibrate_matched, has_latent, tier_rows};
