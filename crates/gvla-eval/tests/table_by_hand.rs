//! Table I recomputed by hand on a 10-row fixture (values in the comments).

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_data::ScoredDecision;
use gvla_eval::{strategy_metrics, EvalError, LatencyRule, RoutedLatency, StrategyKey};

/// (base_ade, slow_ade, base_latency_ms, slow_latency_ms, base_prefill_ms)
const ROWS: [(f64, f64, f64, f64, Option<f64>); 10] = [
    (1.0, 2.0, 100.0, 400.0, Some(60.0)),
    (2.0, 2.5, 100.0, 400.0, Some(60.0)),
    (3.0, 3.0, 110.0, 420.0, Some(60.0)),
    (1.5, 2.0, 90.0, 380.0, Some(50.0)),
    (0.5, 1.5, 100.0, 400.0, Some(60.0)),
    (8.0, 4.0, 100.0, 500.0, Some(60.0)),
    (2.5, 2.0, 100.0, 400.0, None),
    (6.0, 3.0, 120.0, 450.0, Some(70.0)),
    (1.0, 1.2, 100.0, 400.0, Some(60.0)),
    (4.0, 3.5, 100.0, 400.0, Some(60.0)),
];

fn table() -> Vec<ScoredDecision> {
    ROWS.iter()
        .enumerate()
        .map(|(i, &(b, s, bl, sl, p))| ScoredDecision {
            decision_id: format!("d{i}"),
            scene_id: format!("s{i}"),
            region: "de".into(),
            base_ade: b,
            slow_ade: Some(s),
            base_latency_ms: bl,
            slow_latency_ms: Some(sl),
            base_prefill_ms: p,
            embedding: vec![0.0],
            ..Default::default()
        })
        .collect()
}

fn near(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-9, "{a} vs {b}");
}

// With ε_90 = 5.0 from some training region, the long tail (oracle subset) is rows 5 and 7.
fn long_tail() -> Vec<bool> {
    ROWS.iter().map(|r| r.0 >= 5.0).collect()
}

#[test]
fn base_only_by_hand() {
    let m = strategy_metrics(
        StrategyKey::BaseOnly,
        &table(),
        &[false; 10],
        &long_tail(),
        LatencyRule::Direct,
    )
    .unwrap();
    // ADE sum 29.5 → mean 2.95; sorted 0.5 1 1 1.5 2 2.5 3 4 6 8 → median 2.25,
    // P90 at position 8.1 → 6 + 0.1·2 = 6.2; tail {8, 6} → 7, 7.
    near(m.ade_mean, 2.95);
    near(m.ade_median, 2.25);
    near(m.ade_p90, 6.2);
    near(m.ade90_mean.unwrap(), 7.0);
    near(m.ade90_median.unwrap(), 7.0);
    // Latency sum 1020 → 102; squared deviations sum 560 → std √56.
    near(m.latency_mean_ms, 102.0);
    near(m.latency_std_ms, 56f64.sqrt());
    near(m.activation, 0.0);
}

#[test]
fn oracle_and_slow_only_by_hand() {
    let t = table();
    let y = long_tail();
    let o = strategy_metrics(StrategyKey::Oracle, &t, &y, &y, LatencyRule::Direct).unwrap();
    // Rows 5, 7 take the slow ADE 4, 3: sum 22.5 → 2.25; sorted …3 3 4 4 → P90 4.0; tail {4, 3}.
    near(o.ade_mean, 2.25);
    near(o.ade_median, 2.25);
    near(o.ade_p90, 4.0);
    near(o.ade90_mean.unwrap(), 3.5);
    // Latency: 1020 − 100 − 120 + 500 + 450 = 1750 → 175 (routed = slow call alone).
    near(o.latency_mean_ms, 175.0);
    near(o.activation, 0.2);
    let s = strategy_metrics(
        StrategyKey::SlowOnly,
        &t,
        &[true; 10],
        &y,
        LatencyRule::Direct,
    )
    .unwrap();
    near(s.ade_mean, 2.47);
    near(s.latency_mean_ms, 415.0);
    near(s.activation, 1.0);
}

#[test]
fn score_router_latency_by_hand() {
    let t = table();
    let y = long_tail();
    // Routes rows 5 (a true positive) and 6 (a false positive).
    let routes: Vec<bool> = (0..10).map(|i| i == 5 || i == 6).collect();
    let rule = LatencyRule::Router {
        cost_ms: 1.0,
        routed: RoutedLatency::PrefillPlusSlow,
    };
    let m = strategy_metrics(StrategyKey::GovernorStored, &t, &routes, &y, rule).unwrap();
    // ADE: row 5 → 4, row 6 → 2: sum 25 → 2.5; sorted 0.5 1 1 1.5 2 2 3 4 4 6 → median 2, P90 4.2.
    near(m.ade_mean, 2.5);
    near(m.ade_median, 2.0);
    near(m.ade_p90, 4.2);
    near(m.ade90_mean.unwrap(), 5.0); // tail rows 5 → 4, 7 → 6
                                      // Not routed: base + 1 (8 rows: 828). Row 5: prefill 60 + 1 + 500 = 561. Row 6 has no
                                      // prefill column → whole base call 100 + 1 + 400 = 501. Sum 1890 → 189.
    near(m.latency_mean_ms, 189.0);
    let slow_only = LatencyRule::Router {
        cost_ms: 1.0,
        routed: RoutedLatency::SlowOnly,
    };
    let m = strategy_metrics(StrategyKey::GovernorStored, &t, &routes, &y, slow_only).unwrap();
    // Rows 5, 6: 501, 401 → sum 828 + 902 = 1730 → 173.
    near(m.latency_mean_ms, 173.0);
}

#[test]
fn routing_to_a_missing_slow_ade_is_an_error_naming_the_row() {
    let mut t = table();
    t[3].slow_ade = None;
    let e = strategy_metrics(
        StrategyKey::SlowOnly,
        &t,
        &[true; 10],
        &long_tail(),
        LatencyRule::Direct,
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            EvalError::MissingSlow {
                row: 3,
                column: "slow_ade",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("d3") && e.to_string().contains("π_s only"));
    // Not routing row 3 is fine.
    let routes: Vec<bool> = (0..10).map(|i| i != 3).collect();
    assert!(strategy_metrics(
        StrategyKey::Random,
        &t,
        &routes,
        &long_tail(),
        LatencyRule::Direct
    )
    .is_ok());
}
