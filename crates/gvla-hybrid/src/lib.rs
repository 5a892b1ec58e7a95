//! The online hybrid policy: one prefill, governor score, route to fast or slow, anytime fallback under a deadline.
//!
//! [`HybridPolicy::plan`] runs GovernorVLA eq. 8 on one context: the base policy prefills
//! the shared context with the fast instruction l_b, a [`gvla_governor::Router`] (the
//! governor r_phi, or any router that reads the terminal embedding) scores h_last^(L), and
//! the decision is decoded fast (score <= alpha) or slow. Where the modes share weights the slow decode continues from the same KV cache;
//! with a separate reasoner it is a complete call. The fast plan is the anytime fallback
//! when the slow path misses its deadline or its text does not parse.

mod batch;
mod bench;
mod bench_batch;
mod error;
mod hybrid;
mod output;

pub use batch::{Answers, BatchRequest, HybridBatch};
pub use bench::{bench_routing, with_fast_plan, BenchReport};
pub use bench_batch::{bench_batching, BatchBenchReport, BatchSizeRow};
pub use error::HybridError;
pub use hybrid::{FastPlanPolicy, HybridConfig, HybridPolicy, HybridPolicyBuilder, LatentTier};
pub use output::{
    mode_str, Fallback, FallbackReason, HybridOutput, HybridTimings, RouteMode, SlowPath,
};
