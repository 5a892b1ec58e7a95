//! The runtime's latency benchmark (`gvla serve --bench`): what a routed decision costs
//! with KV reuse against a fresh slow call, the governor's share of a fast decision, and
//! the cost of holding the fast plan eagerly. Every number is a median over interleaved
//! repetitions of one run, so ratios compare like with like on a noisy machine.

use crate::hybrid::{FastPlanPolicy, HybridConfig, HybridPolicy};
use crate::output::{HybridOutput, RouteMode};
use crate::HybridError;
use gvla_core::{median, Context};
use gvla_policy::{DecodeOptions, Mode, PlanOutput, Policy, PolicyError};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;

/// Medians in milliseconds (shares and ratios are unitless).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchReport {
    pub contexts: usize,
    pub reps: usize,
    pub policy: String,
    pub slow_path: String,
    /// The base policy's own complete fast call, `plan(ctx, Fast)`.
    pub raw_fast_ms: f64,
    /// A hybrid decision forced fast: prefill + governor + fast decode.
    pub hybrid_fast_ms: f64,
    /// The base prefill (shared context + l_b) within those fast decisions: what KV reuse
    /// can at most save on a routed decision.
    pub prefill_ms: f64,
    /// The governor's score alone, within those fast decisions.
    pub governor_ms: f64,
    /// median over decisions of governor_ms / hybrid total.
    pub governor_share_of_fast: f64,
    /// hybrid_fast / raw_fast: the routing overhead on a fast decision.
    pub fast_overhead_ratio: f64,
    /// A routed slow decision: prefill (l_b) + governor + slow decode reusing the prefix
    /// cache (or the reasoner's call), fast plan lazily (not decoded).
    pub routed_slow_ms: f64,
    /// The slow attempt of that decision alone: prefill + governor + slow decode, without
    /// the fast plan a failed attempt then adds. Equal to `routed_slow_ms` when the slow
    /// text parses; the like-for-like comparison with a fresh slow call either way.
    pub routed_slow_attempt_ms: f64,
    /// routed_slow_attempt / fresh_slow.
    pub attempt_over_fresh: f64,
    /// The same routed slow decision holding the fast plan eagerly (anytime fallback).
    pub routed_slow_eager_ms: f64,
    /// A fresh slow call `plan(ctx, Slow)` on the model that runs the slow path.
    pub fresh_slow_ms: f64,
    /// The routed decision without KV reuse: the base prefill (for the governor), the
    /// governor, then a complete fresh slow call (what a runtime that cannot reuse the
    /// cache pays; with a separate reasoner this *is* the routed path).
    pub routed_no_reuse_ms: f64,
    /// routed_slow_attempt / routed_no_reuse: what KV reuse saves on a routed decision.
    pub reuse_over_no_reuse: f64,
    /// routed_slow / fresh_slow.
    pub routed_over_fresh: f64,
    /// routed_slow_eager / routed_slow: what the eager fast plan costs.
    pub eager_over_lazy: f64,
    /// Decisions whose routed slow outcome equals the fresh slow call's (greedy decoding:
    /// the KV reuse must not change the answer): same waypoints and reasoning, or the same
    /// failure message.
    pub routed_equals_fresh: usize,
    /// Slow decisions that fell back (e.g. unparseable text) in the routed runs.
    pub routed_fallbacks: usize,
    /// Fresh slow calls that failed (e.g. unparseable text), first repetition.
    pub fresh_failures: usize,
    /// The first failure's message, if any (to tell a weak reasoner from a runtime bug).
    pub first_failure: Option<String>,
    pub reasoning_tokens_median: f64,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        f64::NAN
    }
}

#[derive(Default)]
struct Samples {
    raw_fast: Vec<f64>,
    hybrid_fast: Vec<f64>,
    governor: Vec<f64>,
    prefill: Vec<f64>,
    share: Vec<f64>,
    routed: Vec<f64>,
    attempt: Vec<f64>,
    eager: Vec<f64>,
    fresh: Vec<f64>,
    no_reuse: Vec<f64>,
    reasoning: Vec<f64>,
    equal: usize,
    fallbacks: usize,
    fresh_failures: usize,
    first_failure: Option<String>,
}

/// The models one measurement runs.
struct Setup<'a> {
    lazy: &'a HybridPolicy,
    eager: &'a HybridPolicy,
    slow_model: Arc<dyn Policy>,
    opts: DecodeOptions,
}

impl Samples {
    /// Every measurement on one context, in a fixed interleaved order.
    fn measure(
        &mut self,
        st: &Setup<'_>,
        ctx: &Context,
        first_rep: bool,
    ) -> Result<(), HybridError> {
        let (lazy, opts) = (st.lazy, &st.opts);
        let t = Instant::now();
        lazy.base()
            .plan(ctx, Mode::Fast, opts)
            .map_err(HybridError::Base)?;
        self.raw_fast.push(ms_since(t));

        let fast = lazy.plan(ctx, RouteMode::Fast, None)?;
        self.hybrid_fast.push(fast.timings.total_ms);
        self.governor.push(fast.timings.governor_ms);
        self.prefill.push(fast.timings.prefill_ms);
        self.share
            .push(ratio(fast.timings.governor_ms, fast.timings.total_ms));

        let routed = lazy.plan(ctx, RouteMode::Slow, None)?;
        let rt = &routed.timings;
        self.routed.push(rt.total_ms);
        self.attempt
            .push(rt.prefill_ms + rt.governor_ms + rt.decode_slow_ms.unwrap_or(0.0));
        self.eager
            .push(st.eager.plan(ctx, RouteMode::Slow, None)?.timings.total_ms);

        let t = Instant::now();
        let fresh = st.slow_model.plan(ctx, Mode::Slow, opts);
        self.fresh.push(ms_since(t));

        let t = Instant::now();
        {
            let pre = lazy.base().prefill(ctx).map_err(HybridError::Base)?;
            lazy.router().score(pre.embedding())?;
        }
        // Same outcome as `fresh` (greedy); only its time is of interest here.
        let _ = st.slow_model.plan(ctx, Mode::Slow, opts);
        self.no_reuse.push(ms_since(t));

        if first_rep {
            self.outcome(&routed, &fresh);
        }
        Ok(())
    }

    fn outcome(&mut self, routed: &HybridOutput, fresh: &Result<PlanOutput, PolicyError>) {
        self.fallbacks += usize::from(routed.fallback.is_some());
        self.reasoning.push(routed.tokens.reasoning as f64);
        let same = match fresh {
            Ok(f) => {
                routed.fallback.is_none()
                    && f.waypoints == routed.waypoints
                    && f.reasoning == routed.reasoning
            }
            Err(e) => {
                self.fresh_failures += 1;
                self.first_failure.get_or_insert_with(|| e.to_string());
                routed
                    .fallback
                    .as_ref()
                    .is_some_and(|f| f.detail == e.to_string())
            }
        };
        self.equal += usize::from(same);
    }

    fn report(self, lazy: &HybridPolicy, contexts: usize, reps: usize) -> BenchReport {
        let m = |v: &[f64]| median(v).unwrap_or(f64::NAN);
        BenchReport {
            contexts,
            reps,
            policy: lazy.base().info().name,
            slow_path: lazy.slow_path().as_str().into(),
            raw_fast_ms: m(&self.raw_fast),
            hybrid_fast_ms: m(&self.hybrid_fast),
            prefill_ms: m(&self.prefill),
            governor_ms: m(&self.governor),
            governor_share_of_fast: m(&self.share),
            fast_overhead_ratio: ratio(m(&self.hybrid_fast), m(&self.raw_fast)),
            routed_slow_ms: m(&self.routed),
            routed_slow_attempt_ms: m(&self.attempt),
            attempt_over_fresh: ratio(m(&self.attempt), m(&self.fresh)),
            routed_slow_eager_ms: m(&self.eager),
            fresh_slow_ms: m(&self.fresh),
            routed_over_fresh: ratio(m(&self.routed), m(&self.fresh)),
            routed_no_reuse_ms: m(&self.no_reuse),
            reuse_over_no_reuse: ratio(m(&self.attempt), m(&self.no_reuse)),
            eager_over_lazy: ratio(m(&self.eager), m(&self.routed)),
            routed_equals_fresh: self.equal,
            routed_fallbacks: self.fallbacks,
            fresh_failures: self.fresh_failures,
            first_failure: self.first_failure,
            reasoning_tokens_median: m(&self.reasoning),
        }
    }
}

/// Runs every measurement `reps` times over `contexts`, interleaved per context.
/// `lazy` and `eager` must wrap the same models and router (see [`with_fast_plan`]).
pub fn bench_routing(
    lazy: &HybridPolicy,
    eager: &HybridPolicy,
    contexts: &[Context],
    reps: usize,
) -> Result<BenchReport, HybridError> {
    let setup = Setup {
        lazy,
        eager,
        slow_model: lazy.reasoner().unwrap_or(lazy.base()).clone(),
        opts: lazy.config().decode.clone(),
    };
    let reps = reps.max(1);
    let mut s = Samples::default();
    for rep in 0..reps {
        for ctx in contexts {
            s.measure(&setup, ctx, rep == 0)?;
        }
    }
    Ok(s.report(lazy, contexts.len(), reps))
}

/// A config equal to `base` but with the given fast-plan policy (for the eager/lazy pair).
pub fn with_fast_plan(base: &HybridConfig, fast_plan: FastPlanPolicy) -> HybridConfig {
    HybridConfig {
        fast_plan,
        ..base.clone()
    }
}
