//! The whole evaluation on a synthetic shifted region (see gvla_governor::synthetic_scored).

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_eval::{evaluate, EvalConfig, EvalError};
use gvla_governor::{synthetic_scored, train_governor, GovernorConfig, SyntheticConfig};

#[test]
fn every_strategy_in_one_run_and_the_report_files() {
    let (train, test) = synthetic_scored(&SyntheticConfig {
        d: 32,
        n_train: 5000,
        n_test: 3000,
        seed: 3,
        ..Default::default()
    });
    let (gov, _) = train_governor(&train, &GovernorConfig::default(), false).unwrap();
    let cfg = EvalConfig {
        measure_router_cost: false,
        ..Default::default()
    };
    let r = evaluate(&train, &test, &gov, &cfg).unwrap();
    let names: Vec<&str> = r.strategies.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "π_b only",
            "π_s only",
            "Random",
            "Mahalanobis",
            "AESOP",
            "Governor (ours)",
            "Oracle"
        ]
    );
    let by = |n: &str| r.strategies.iter().find(|s| s.name == n).unwrap();
    let (random, oracle, gov_m) = (by("Random"), by("Oracle"), by("Governor (ours)"));
    assert_eq!(
        random.n_routed,
        (oracle.activation * test.len() as f64).round() as usize
    );
    assert!(
        oracle.activation > 0.1,
        "the shifted region has more long-tail decisions"
    );
    for name in ["Mahalanobis", "AESOP"] {
        let c = &by(name).router.as_ref().unwrap().calibration;
        assert!(
            c.achieved.fpr <= 0.05 && c.achieved.fpr > 0.04,
            "{name}: {:?}",
            c.achieved
        );
    }
    let auc = |n: &str| by(n).router.as_ref().unwrap().test_auroc;
    println!("{}", r.table_markdown());
    assert!(auc("Governor (ours)") > auc("Mahalanobis") && auc("Governor (ours)") > auc("AESOP"));
    assert!(gov_m.ade90_mean.unwrap() < by("π_b only").ade90_mean.unwrap());
    assert!(oracle.ade_mean < gov_m.ade_mean);

    let dir = tempfile::tempdir().unwrap();
    r.write(dir.path()).unwrap();
    for f in [
        "table.md",
        "table.csv",
        "metrics.json",
        "config.json",
        "roc.svg",
        "fig2_scatter.svg",
        "ade_cdf.svg",
    ] {
        let len = std::fs::metadata(dir.path().join(f)).unwrap().len();
        assert!(len > 200, "{f}: {len} bytes");
    }
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["strategies"].as_array().unwrap().len(), 7);
    let md = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
    assert!(md.contains("Latency per decision") && md.contains("ε_90"));

    // Slow-only needs slow_ade on every test row.
    let mut broken = test.clone();
    broken[17].slow_ade = None;
    let e = evaluate(&train, &broken, &gov, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::MissingSlow { row: 17, .. }), "{e}");
}
