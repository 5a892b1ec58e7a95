//! Unit tests of three-tier routing and its calibration on small synthetic score tables.

use super::*;
use crate::{calibrate_budget, BudgetRow, CalibrationMethod};

/// Fast 10 ms, latent 20 ms, textual 50 ms.
fn row(score: f64, fast: f64, latent: f64, textual: f64) -> TierRow {
    TierRow {
        score,
        outcomes: [(fast, 10.0), (latent, 20.0), (textual, 50.0)],
    }
}

/// Ranked by score: A 0.9, B 0.8, C 0.5, D 0.1 (fast-only ADE sum 15, latency 40).
fn table() -> Vec<TierRow> {
    vec![
        row(0.5, 3.0, 2.0, 2.0),
        row(0.9, 6.0, 4.0, 1.0),
        row(0.1, 1.0, 1.0, 1.0),
        row(0.8, 5.0, 2.0, 2.0),
    ]
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn thresholds_route_three_ways_and_are_checked() {
    let t = TierThresholds::new(0.2, 0.6).unwrap();
    assert_eq!(t.tier(0.2), Tier::Fast);
    assert_eq!(t.tier(0.3), Tier::Latent);
    assert_eq!(t.tier(0.6), Tier::Latent);
    assert_eq!(t.tier(0.61), Tier::Textual);
    assert!(TierThresholds::new(0.7, 0.6).is_err());
    assert!(TierThresholds::new(f64::NAN, 0.6).is_err());
    // Equal thresholds: the two-tier rule, nothing latent.
    let two = TierThresholds::new(0.5, 0.5).unwrap();
    assert!([0.1, 0.5, 0.9].iter().all(|&s| two.tier(s) != Tier::Latent));
}

#[test]
fn budget_by_hand() {
    let rows = table();
    // Budget 20 ms (sum 80): latent for A, B, C (sum 70, ADE 4+2+2+1 = 9) beats textual A
    // (sum 80, ADE 10); latent for all four ties at 9 and routes more: the first wins.
    let c = calibrate_tier_budget(&rows, 20.0, "t").unwrap();
    assert!(
        close(c.thresholds.textual, 0.9) && close(c.thresholds.latent, 0.1),
        "{c:?}"
    );
    assert!(
        close(c.mean_ade, 2.25) && close(c.mean_latency_ms, 17.5),
        "{c:?}"
    );
    assert!(close(c.shares.latent, 0.75) && close(c.shares.textual, 0.0));
    // Budget 30 ms (sum 120): textual A, latent B and C (sum 100, ADE 6).
    let c = calibrate_tier_budget(&rows, 30.0, "t").unwrap();
    assert!(
        close(c.thresholds.textual, 0.8) && close(c.thresholds.latent, 0.1),
        "{c:?}"
    );
    assert!(close(c.mean_ade, 1.5) && close(c.mean_latency_ms, 25.0));
    // Budget = fast only: nothing leaves the fast tier.
    let c = calibrate_tier_budget(&rows, 10.0, "t").unwrap();
    assert!(
        close(c.shares.fast, 1.0) && close(c.mean_ade, 3.75),
        "{c:?}"
    );
    assert_eq!(
        c.method,
        TierMethod::Budget {
            max_latency_ms: 10.0
        }
    );
}

#[test]
fn a_budget_below_fast_only_is_a_clear_error() {
    let e = calibrate_tier_budget(&table(), 9.0, "t").unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("latency budget") && msg.contains("fast only: 10.000"),
        "{msg}"
    );
    assert!(calibrate_tier_budget(&[], 20.0, "t").is_err());
    assert!(calibrate_tier_budget(&table(), f64::NAN, "t").is_err());
    let mut bad = table();
    bad[2].outcomes[1].0 = f64::INFINITY;
    let e = calibrate_tier_budget(&bad, 20.0, "t").unwrap_err();
    assert!(
        matches!(e, GovernorError::NonFinite { index: 2, .. }),
        "{e}"
    );
}

#[test]
fn rates_by_hand() {
    let c = calibrate_tier_rates(&table(), 0.5, 0.25, "t").unwrap();
    assert!(
        close(c.thresholds.textual, 0.8) && close(c.thresholds.latent, 0.1),
        "{c:?}"
    );
    let s = c.shares;
    assert!(close(s.fast, 0.25) && close(s.latent, 0.5) && close(s.textual, 0.25));
    // ADE: textual A 1, latent B 2 and C 2, fast D 1.
    assert!(close(c.mean_ade, 1.5));
    assert!(calibrate_tier_rates(&table(), 0.8, 0.3, "t").is_err());
    assert!(calibrate_tier_rates(&table(), -0.1, 0.3, "t").is_err());
}

#[test]
fn ties_are_never_split() {
    // Three decisions share the top score: a cut inside them is no candidate.
    let rows = vec![
        row(0.7, 5.0, 1.0, 1.0),
        row(0.7, 5.0, 1.0, 1.0),
        row(0.7, 5.0, 1.0, 1.0),
        row(0.2, 1.0, 1.0, 1.0),
    ];
    // Budget 16 ms (sum 64): latent for one or two would fit, all three (sum 70) does not.
    let c = calibrate_tier_budget(&rows, 16.0, "t").unwrap();
    assert!(close(c.shares.fast, 1.0), "{c:?}");
    let c = calibrate_tier_budget(&rows, 17.5, "t").unwrap();
    assert!(
        close(c.shares.latent, 0.75) && close(c.thresholds.latent, 0.2),
        "{c:?}"
    );
}

#[test]
fn a_useless_latent_tier_reduces_to_the_two_tier_budget() {
    // Latent = fast ADE at a higher cost: the optimum never uses it, and the textual
    // threshold is the two-tier budget calibration's α.
    let ades = [
        (0.9, 5.0, 2.0),
        (0.7, 4.0, 2.0),
        (0.5, 1.0, 2.0),
        (0.4, 3.0, 2.0),
    ];
    let rows: Vec<TierRow> = ades.iter().map(|&(s, f, t)| row(s, f, f, t)).collect();
    let two: Vec<BudgetRow> = ades
        .iter()
        .map(|&(score, fast_ade, slow_ade)| BudgetRow {
            score,
            fast_ade,
            fast_latency_ms: 10.0,
            slow_ade,
            routed_latency_ms: 50.0,
        })
        .collect();
    for budget in [10.0, 20.0, 30.0, 1e9] {
        let three = calibrate_tier_budget(&rows, budget, "t").unwrap();
        let c = calibrate_budget(&two, None, budget, "t").unwrap();
        let CalibrationMethod::Budget { mean_ade, .. } = c.method else {
            panic!("{:?}", c.method)
        };
        assert!(close(three.shares.latent, 0.0), "{budget}: {three:?}");
        assert!(
            close(three.mean_ade, mean_ade),
            "{budget}: {three:?} vs {c:?}"
        );
        assert!(close(three.thresholds.textual, c.threshold), "{budget}");
    }
}

#[test]
fn the_calibration_record_round_trips() {
    let c = calibrate_tier_budget(&table(), 30.0, "us validation").unwrap();
    let json = serde_json::to_string(&c).unwrap();
    let back: TierCalibration = serde_json::from_str(&json).unwrap();
    assert_eq!(back, c);
    assert!(serde_json::from_str::<TierCalibration>(&json.replace("\"shares\"", "\"x\"")).is_err());
}
