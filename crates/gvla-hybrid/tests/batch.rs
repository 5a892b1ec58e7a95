//! The hybrid over a continuous batch answers every decision exactly as `plan` does alone:
//! same route, same waypoints and reasoning, same fallbacks — with decisions admitted in
//! two groups (the second joining mid-decode), fast and slow decodes in one batch.

#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] fns

use gvla_hybrid::{
    BatchRequest, FastPlanPolicy, HybridConfig, HybridOutput, HybridPolicy, RouteMode,
};
use gvla_policy::DecodeOptions;
use gvla_testkit::fixture;
use std::collections::HashMap;
use std::time::Instant;

fn hybrid(fast_plan: FastPlanPolicy) -> HybridPolicy {
    let f = fixture();
    let config = HybridConfig {
        fast_plan,
        decode: DecodeOptions {
            max_reasoning_tokens: 40,
            ..DecodeOptions::default()
        },
        ..HybridConfig::default()
    };
    HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .config(config)
        .build()
        .unwrap()
}

fn assert_same(a: &HybridOutput, b: &HybridOutput, what: &str) {
    assert_eq!(a.waypoints, b.waypoints, "{what}: waypoints");
    assert_eq!(a.reasoning, b.reasoning, "{what}: reasoning");
    assert_eq!(
        (a.route, a.tier, a.mode_used),
        (b.route, b.tier, b.mode_used),
        "{what}: route"
    );
    assert_eq!(a.score.to_bits(), b.score.to_bits(), "{what}: score bits");
    assert_eq!(
        a.fallback.as_ref().map(|f| f.reason),
        b.fallback.as_ref().map(|f| f.reason),
        "{what}: fallback"
    );
    assert_eq!(a.tokens, b.tokens, "{what}: tokens");
    assert_eq!(a.slow_path, b.slow_path, "{what}: slow path");
}

/// Plans `ctxs[i]` in `modes[i]` through one batch, the second half joining after a few
/// steps; returns the answers by index and the largest decode batch seen.
fn batched(
    h: &HybridPolicy,
    modes: &[RouteMode],
    deadline: Option<Instant>,
) -> (HashMap<u64, HybridOutput>, usize) {
    let f = fixture();
    let mut b = h.batch().expect("shared weights batch");
    let mut got = HashMap::new();
    let mut widest = 0;
    let n = modes.len();
    for (lo, hi) in [(0, n / 2), (n / 2, n)] {
        let reqs: Vec<BatchRequest> = (lo..hi)
            .map(|i| BatchRequest {
                key: i as u64,
                ctx: &f.contexts[i],
                mode: modes[i],
                deadline,
            })
            .collect();
        for (k, a) in b.admit(&reqs) {
            got.insert(k, a.unwrap());
        }
        let steps = if lo == 0 { 4 } else { usize::MAX };
        for _ in 0..steps {
            if b.pending() == 0 {
                break;
            }
            widest = widest.max(b.running());
            for (k, a) in b.step().unwrap() {
                got.insert(k, a.unwrap());
            }
        }
    }
    (got, widest)
}

#[test]
fn batched_decisions_equal_unbatched_ones() {
    let modes: Vec<RouteMode> = (0..12)
        .map(|i| [RouteMode::Auto, RouteMode::Fast, RouteMode::Slow][i % 3])
        .collect();
    for policy in [FastPlanPolicy::Lazy, FastPlanPolicy::Eager] {
        let h = hybrid(policy);
        let (got, widest) = batched(&h, &modes, None);
        assert!(
            widest >= 8,
            "{policy:?}: the groups never shared a step ({widest})"
        );
        assert_eq!(got.len(), modes.len());
        for (i, &mode) in modes.iter().enumerate() {
            let want = h.plan(&fixture().contexts[i], mode, None).unwrap();
            assert_same(
                &want,
                &got[&(i as u64)],
                &format!("{policy:?} decision {i} {mode:?}"),
            );
        }
    }
}

#[test]
fn a_passed_deadline_falls_back_per_decision_as_unbatched() {
    let h = hybrid(FastPlanPolicy::EagerUnderDeadline);
    let modes = vec![
        RouteMode::Slow,
        RouteMode::Fast,
        RouteMode::Slow,
        RouteMode::Auto,
    ];
    let past = Instant::now();
    let (got, _) = batched(&h, &modes, Some(past));
    for (i, &mode) in modes.iter().enumerate() {
        let want = h.plan(&fixture().contexts[i], mode, Some(past)).unwrap();
        let out = &got[&(i as u64)];
        assert_same(&want, out, &format!("decision {i} {mode:?}"));
        assert!(out.deadline_missed);
        if mode == RouteMode::Slow {
            assert!(
                out.fallback.is_some(),
                "decision {i}: no fallback past the deadline"
            );
        }
    }
}

/// The batching benchmark checks every batched answer against the unbatched one: on the
/// fixture every size reports all of them identical, the batch sizes it ran, and a decode
/// batch wider than one row where more than one decision was in flight.
#[test]
fn the_batching_benchmark_runs_every_size_on_the_same_answers() {
    let h = hybrid(FastPlanPolicy::Lazy);
    let ctxs = &fixture().contexts[..9];
    let r = gvla_hybrid::bench_batching(&h, ctxs, RouteMode::Auto, &[2, 5, 1], 64, 2).unwrap();
    let sizes: Vec<usize> = r.sizes.iter().map(|s| s.max_batch).collect();
    assert_eq!(sizes, [1, 2, 5], "size 1 always first, once");
    for s in &r.sizes {
        assert_eq!(s.identical, ctxs.len(), "size {}", s.max_batch);
        assert!(s.ms_per_decision > 0.0 && s.decisions_per_s.is_finite());
        if s.max_batch > 1 {
            assert!(s.mean_decode_rows > 1.0, "size {}: {s:?}", s.max_batch);
        }
    }
    assert_eq!(r.sizes[0].speedup_over_unbatched, 1.0);
}

/// A hybrid that cannot batch (a separate reasoner) is an error, not a panic.
#[test]
fn the_batching_benchmark_refuses_a_hybrid_without_a_batch() {
    let f = fixture();
    let h = HybridPolicy::builder(f.base.clone(), f.governor.clone())
        .reasoner(f.shared.clone())
        .build()
        .unwrap();
    let err = gvla_hybrid::bench_batching(&h, &f.contexts[..2], RouteMode::Fast, &[2], 64, 1)
        .unwrap_err();
    assert!(err.to_string().contains("no batch"), "{err}");
}
