//! The whole evaluation on a synthetic shifted region (see gvla_governor::synthetic_scored),
//! and the latent tier's rows (π_z only, three-tier) where the tables carry latent columns.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_core::NoProgress;
use gvla_data::ScoredDecision;
use gvla_eval::{
    evaluate, tier_rows, CalibrationData, EvalConfig, EvalError, LatencyRule, StrategyKey,
};
use gvla_governor::{
    synthetic_scored, train_governor, GovernorConfig, Router, SyntheticConfig, Tier, TierMethod,
};

#[test]
fn every_strategy_in_one_run_and_the_report_files() {
    let (train, test) = synthetic_scored(&SyntheticConfig {
        d: 32,
        n_train: 5000,
        n_test: 3000,
        seed: 3,
        ..Default::default()
    });
    let (gov, _) = train_governor(&train, &GovernorConfig::default(), &NoProgress).unwrap();
    let cfg = EvalConfig {
        measure_router_cost: false,
        ..Default::default()
    };
    let none = CalibrationData::default();
    let r = evaluate(&train, &test, &gov, &none, &cfg).unwrap();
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
    // AUPRC beside AUROC, both with scene-bootstrap intervals around the point estimate.
    for name in ["Mahalanobis", "AESOP", "Governor (ours)"] {
        let m = by(name).router.as_ref().unwrap();
        for (p, ci) in [
            (m.test_auroc, m.test_auroc_ci),
            (m.test_auprc, m.test_auprc_ci),
        ] {
            let [lo, hi] = ci.unwrap();
            assert!(lo <= p && p <= hi, "{name}: {p} not in [{lo}, {hi}]");
        }
        assert!(m.test_auprc > 0.0 && m.test_auprc <= 1.0);
    }
    assert!(by("Governor (ours)").router.as_ref().unwrap().test_auprc > oracle.activation);
    assert_eq!(r.bootstrap.resamples, 1000);
    assert_eq!(r.n_long_tail, oracle.n_routed);
    assert!(
        r.slow_parse_rate.is_none(),
        "synthetic tables carry no parse flag"
    );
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
    assert!(md.contains("Test long-tail share") && md.contains("AUPRC"));
    let s0 = &m["strategies"][0];
    assert_eq!(s0["key"], "base_only");
    assert_eq!(s0["ade_mean_rel_ci"][0].as_f64().unwrap(), 0.0);
    let g = &m["strategies"][5];
    assert_eq!(g["key"], "governor_stored");
    assert!(g["gap_captured_ci"].as_array().unwrap().len() == 2);
    assert!(g["router"]["test_auprc_ci"].as_array().unwrap().len() == 2);

    // Slow-only needs slow_ade on every test row.
    let mut broken = test.clone();
    broken[17].slow_ade = None;
    let e = evaluate(&train, &broken, &gov, &none, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::MissingSlow { row: 17, .. }), "{e}");
}

/// Every 4th scene of `rows` (in table order) on one side, the rest on the other.
fn split_scenes(rows: &[ScoredDecision]) -> (Vec<ScoredDecision>, Vec<ScoredDecision>) {
    let mut scenes: Vec<&str> = rows.iter().map(|r| r.scene_id.as_str()).collect();
    scenes.dedup();
    let pick: std::collections::HashSet<&str> = scenes.iter().step_by(4).copied().collect();
    rows.iter()
        .cloned()
        .partition(|r| pick.contains(r.scene_id.as_str()))
}

#[test]
fn every_calibration_mode_is_a_row() {
    let (us, de) = synthetic_scored(&SyntheticConfig {
        d: 24,
        n_train: 5000,
        n_test: 4000,
        seed: 11,
        ..Default::default()
    });
    let (us_val, train) = split_scenes(&us);
    let (de_cal, test) = split_scenes(&de);
    let (gov, _) = train_governor(&train, &GovernorConfig::default(), &NoProgress).unwrap();
    let cfg = EvalConfig {
        measure_router_cost: false,
        bootstrap: 200,
        latency_budget_rel: 0.2,
        ..Default::default()
    };
    let data = CalibrationData {
        us_val: Some(&us_val),
        de_cal: Some(&de_cal),
    };
    let r = evaluate(&train, &test, &gov, &data, &cfg).unwrap();
    let keys: Vec<StrategyKey> = r.strategies.iter().map(|s| s.key).collect();
    use StrategyKey::*;
    assert_eq!(
        keys,
        [
            BaseOnly,
            SlowOnly,
            Random,
            Mahalanobis,
            Aesop,
            GovernorUsValFpr,
            GovernorDeRate,
            GovernorDeFpr,
            GovernorDeConformal,
            GovernorBudget,
            Oracle
        ]
    );
    println!("{}\n{}", r.table_markdown(), r.notes_markdown());
    let cal = |k: StrategyKey| {
        let row = r.strategies.iter().find(|s| s.key == k).unwrap();
        row.router.as_ref().unwrap().calibration.clone()
    };
    // (a) and (c): at most 5% of the calibration negatives above α.
    for k in [GovernorUsValFpr, GovernorDeFpr] {
        assert!(cal(k).achieved.fpr <= 0.05, "{k:?}");
    }
    assert!(cal(GovernorDeConformal).fpr_bound.unwrap() <= 0.05);
    // (b): 14% of the de calibration decisions routed.
    assert!((cal(GovernorDeRate).achieved.activation - 0.14).abs() < 1e-3);
    // (d): the mean latency on the calibration split stays within 1.2× the fast-only one.
    let base_ms = de_cal.iter().map(|r| r.base_latency_ms).sum::<f64>() / de_cal.len() as f64;
    let gvla_governor::CalibrationMethod::Budget {
        max_latency_ms,
        mean_latency_ms,
        ..
    } = cal(GovernorBudget).method
    else {
        panic!("not a budget calibration")
    };
    assert!((max_latency_ms - 1.2 * base_ms).abs() < 1e-6 && mean_latency_ms <= max_latency_ms);
    assert_eq!(r.de_cal.unwrap().decisions, de_cal.len());
    assert_eq!(r.us_val.unwrap().decisions, us_val.len());

    // A calibration split that shares a scene with the test set is refused.
    let mut leaky = de_cal.clone();
    leaky.push(test[0].clone());
    let bad = CalibrationData {
        us_val: None,
        de_cal: Some(&leaky),
    };
    let e = evaluate(&train, &test, &gov, &bad, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::Overlap { shared: 1, .. }), "{e}");
}

/// A latent tier between the two: better than π_b on hard decisions, cheaper than π_s.
fn with_latent(rows: &[ScoredDecision]) -> Vec<ScoredDecision> {
    rows.iter()
        .map(|r| ScoredDecision {
            latent_ade: Some(0.75 * r.base_ade + 0.7),
            latent_latency_ms: Some(r.base_latency_ms + 300.0),
            latent_parsed: Some(true),
            ..r.clone()
        })
        .collect()
}

#[test]
fn latent_rows_appear_only_with_latent_columns_and_leave_the_others_unchanged() {
    let (us, de) = synthetic_scored(&SyntheticConfig {
        d: 16,
        n_train: 3000,
        n_test: 1500,
        seed: 5,
        ..Default::default()
    });
    let (us_val, train) = split_scenes(&us);
    let (gov, _) = train_governor(&train, &GovernorConfig::default(), &NoProgress).unwrap();
    let cfg = EvalConfig {
        measure_router_cost: false,
        bootstrap: 50,
        ..Default::default()
    };
    let plain = CalibrationData {
        us_val: Some(&us_val),
        de_cal: None,
    };
    let old = evaluate(&train, &de, &gov, &plain, &cfg).unwrap();
    let old_keys: Vec<StrategyKey> = old.strategies.iter().map(|s| s.key).collect();
    assert!(!old_keys.contains(&StrategyKey::LatentOnly));
    assert!(!old_keys.contains(&StrategyKey::ThreeTier));
    assert!(old.strategies.iter().all(|s| s.tier_shares.is_none()));

    let (val_z, test_z) = (with_latent(&us_val), with_latent(&de));
    let data = CalibrationData {
        us_val: Some(&val_z),
        de_cal: None,
    };
    let new = evaluate(&train, &test_z, &gov, &data, &cfg).unwrap();
    // Every old row is unchanged, bootstrap intervals included.
    for o in &old.strategies {
        let n = new.strategies.iter().find(|s| s.key == o.key).unwrap();
        assert_eq!(n, o, "{:?}", o.key);
    }
    let row = |k| new.strategies.iter().find(|s| s.key == k).unwrap();
    let z = row(StrategyKey::LatentOnly);
    let mean_z = test_z.iter().map(|r| r.latent_ade.unwrap()).sum::<f64>() / de.len() as f64;
    assert!((z.ade_mean - mean_z).abs() < 1e-9 && z.ade_mean_rel_ci.is_some());
    assert_eq!(z.tier_shares.unwrap().latent, 1.0);

    // Three-tier: within the two-tier governor's mean latency on the validation scenes, and
    // no worse there (the two-tier thresholds are one of its candidates).
    let t = row(StrategyKey::ThreeTier);
    let two = row(StrategyKey::GovernorUsValFpr);
    let alpha = two.router.as_ref().unwrap().threshold;
    let cal = t.tier_calibration.as_ref().unwrap();
    let scores = gov.score_rows(&val_z).unwrap();
    let rule = two.latency_rule;
    let rows = tier_rows(&val_z, &scores, rule).unwrap();
    let (mut ade, mut lat) = (0.0, 0.0);
    for r in &rows {
        let tier = if r.score > alpha {
            Tier::Textual
        } else {
            Tier::Fast
        };
        ade += r.outcomes[tier as usize].0;
        lat += r.outcomes[tier as usize].1;
    }
    let n = rows.len() as f64;
    let TierMethod::Budget { max_latency_ms } = cal.method else {
        panic!("{:?}", cal.method)
    };
    assert!((max_latency_ms - lat / n).abs() < 1e-9, "{cal:?}");
    assert!(cal.mean_latency_ms <= max_latency_ms * (1.0 + 1e-12));
    assert!(
        cal.mean_ade <= ade / n + 1e-12,
        "{} vs {}",
        cal.mean_ade,
        ade / n
    );
    assert!(matches!(rule, LatencyRule::Router { .. }));
    assert!(
        new.notes_markdown().contains("α_z"),
        "{}",
        new.notes_markdown()
    );
    let dir = tempfile::tempdir().unwrap();
    new.write(dir.path()).unwrap();
    let saved: gvla_governor::TierCalibration =
        serde_json::from_slice(&std::fs::read(dir.path().join(gvla_eval::TIERS_FILE)).unwrap())
            .unwrap();
    assert_eq!(&saved, cal);

    // Latent columns on the test table only: π_z only, but no three-tier row.
    let partial = evaluate(&train, &test_z, &gov, &plain, &cfg).unwrap();
    let keys: Vec<StrategyKey> = partial.strategies.iter().map(|s| s.key).collect();
    assert!(keys.contains(&StrategyKey::LatentOnly) && !keys.contains(&StrategyKey::ThreeTier));
}
