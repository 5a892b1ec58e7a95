//! A router's per-decision cost: the median wall time of single-decision scoring, added to
//! every decision of its Table I rows (`LatencyRule::Router`).

use std::time::Instant;

use gvla_data::ScoredDecision;
use gvla_governor::Router;

use crate::EvalError;

/// Median wall time of `router.score` over up to `samples` rows (cycled), ms.
pub fn router_cost_ms(
    router: &dyn Router,
    rows: &[ScoredDecision],
    samples: usize,
) -> Result<f64, EvalError> {
    let err = |source| EvalError::Router {
        strategy: router.name(),
        source,
    };
    let inputs = router.input().rows(rows, Some(router.dim())).map_err(err)?;
    let mut times = Vec::with_capacity(samples);
    for x in inputs.iter().cycle().take(samples.max(1)) {
        let t = Instant::now();
        router.score(x).map_err(err)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(gvla_core::median(&times).unwrap_or(0.0))
}
