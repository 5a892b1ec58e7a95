//! The demo end to end: the quick preset writes every artifact with the structure Table I
//! requires, and the same seed reproduces the same numbers.

#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_data::read_scored;
use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn gvla(args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(args)
        .output()
        .expect("running gvla");
    assert!(
        out.status.success(),
        "gvla {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

const STRATEGIES: [&str; 13] = [
    "π_b only",
    "π_s only",
    "π_z only (latent)",
    "Random",
    "Mahalanobis",
    "AESOP",
    "Governor (a: FPR on us val)",
    "Governor (b: rate on unlabelled de)",
    "Governor (c: FPR on labelled de)",
    "Governor (c: conformal on labelled de)",
    "Governor (d: latency budget)",
    "Three-tier governor (fast / latent / textual)",
    "Oracle",
];

#[test]
fn quick_preset_writes_a_complete_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let out_s = out.to_str().unwrap();
    gvla(&["demo", "--preset", "quick", "--out", out_s, "--no-progress"]);

    for f in [
        "report.md",
        "metrics.json",
        "demo_config.json",
        "eval/table.md",
        "eval/table.csv",
        "eval/metrics.json",
        "eval/roc.svg",
        "eval/fig2_scatter.svg",
        "eval/ade_cdf.svg",
        "scored/de_cal.parquet",
        "scored/de_test.parquet",
        "curated/long_tail.jsonl",
        "governor/governor.json",
        "governor/governor.safetensors",
        "closed_loop/closed_loop.md",
        "closed_loop/closed_loop.json",
        "closed_loop/closed_loop_replay.png",
        "closed_loop/closed_loop_curve.svg",
    ] {
        let p = out.join(f);
        assert!(
            p.is_file() && std::fs::metadata(&p).unwrap().len() > 0,
            "{f} missing or empty"
        );
    }
    // The governor trained on the training scenes (out-of-fold errors) and on its own fresh
    // `us` scenes, whose ids no training or validation scene has.
    let fresh = read_scored(&out.join("scored/us_governor.parquet")).unwrap();
    let us = read_scored(&out.join("scored/us_fast.parquet")).unwrap();
    let scenes = |rows: &[gvla_data::ScoredDecision]| -> std::collections::HashSet<String> {
        rows.iter().map(|r| r.scene_id.clone()).collect()
    };
    assert_eq!(scenes(&fresh).len(), 480);
    assert!(scenes(&fresh).is_disjoint(&scenes(&us)));
    let training = &json(&out.join("governor/governor.json"))["training"];
    let rows = training["n_train"].as_u64().unwrap() + training["n_val"].as_u64().unwrap();
    let oof = read_scored(&out.join("scored/us_oof.parquet")).unwrap();
    assert_eq!(rows as usize, oof.len() + fresh.len(), "{training}");

    let m = json(&out.join("metrics.json"));
    let strategies = m["eval"]["strategies"].as_array().unwrap();
    let names: Vec<&str> = strategies
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, STRATEGIES);

    // The oracle activates exactly where base ADE ≥ ε_90 of the training region, on the
    // `de` test split (scene-disjoint from the `de` calibration split).
    let eps = m["eval"]["epsilon_90"].as_f64().unwrap();
    let test = read_scored(&out.join("scored/de_test.parquet")).unwrap();
    let cal = read_scored(&out.join("scored/de_cal.parquet")).unwrap();
    assert!(cal
        .iter()
        .all(|c| test.iter().all(|t| t.scene_id != c.scene_id)));
    let want = test.iter().filter(|r| r.base_ade >= eps).count();
    assert_eq!(m["eval"]["n_long_tail"].as_u64().unwrap() as usize, want);
    let by_key = |k: &str| strategies.iter().find(|s| s["key"] == k).unwrap();
    let oracle = by_key("oracle");
    assert_eq!(oracle["n_routed"].as_u64().unwrap() as usize, want);
    assert_eq!(oracle["n"].as_u64().unwrap() as usize, test.len());
    // CI exercises reasoning: the quick reasoner's chains of thought parse into plans.
    let parsed = m["eval"]["slow_parse_rate"].as_f64().unwrap();
    assert!(parsed >= 0.9, "only {parsed} of the slow outputs parsed");
    let parsed_test = test.iter().filter(|r| r.slow_parsed == Some(true)).count();
    assert!(parsed_test as f64 >= 0.9 * test.len() as f64);
    assert!(m["reasoner"][0]["epochs"]
        .as_array()
        .is_some_and(|e| !e.is_empty()));
    assert_eq!(strategies[0]["activation"].as_f64().unwrap(), 0.0);
    assert_eq!(strategies[1]["activation"].as_f64().unwrap(), 1.0);
    // The latent tier ran for real: every test decision has a parsed latent plan of its own.
    assert!(test.iter().all(|r| r.latent_parsed == Some(true)));
    assert!(test
        .iter()
        .all(|r| r.latent_ade.is_some_and(f64::is_finite)));
    let three = &strategies[STRATEGIES.len() - 2]["tier_shares"];
    let shares: f64 = ["fast", "latent", "textual"]
        .iter()
        .map(|t| three[t].as_f64().unwrap())
        .sum();
    assert!((shares - 1.0).abs() < 1e-9, "{three}");

    for s in strategies.iter().filter(|s| !s["router"].is_null()) {
        let auroc = s["router"]["test_auroc"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&auroc), "{}: AUROC {auroc}", s["name"]);
        let auprc = s["router"]["test_auprc"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&auprc), "{}: AUPRC {auprc}", s["name"]);
        assert_eq!(s["router"]["test_auroc_ci"].as_array().unwrap().len(), 2);
        assert_eq!(s["ade_mean_rel_ci"].as_array().unwrap().len(), 2);
    }
    // Both regions summarised, with the long tail a strict subset of the population.
    let regions = m["regions"].as_array().unwrap();
    assert_eq!(regions.len(), 3);
    for r in regions {
        let all = r["population"]["base"]["n"].as_u64().unwrap();
        let tail = r["long_tail"]["base"]["n"].as_u64().unwrap();
        assert!(all > 0 && tail > 0 && tail < all, "{r}");
    }
    // The quick preset trains on ≈ 1.5 k `us` decisions, and even there π_b must learn
    // something: on held-out `us` scenes it beats constant-velocity extrapolation.
    let us_val = &regions[0]["population"];
    assert_eq!(regions[0]["region"], "us_val");
    let (fast, cv) = (
        us_val["base"]["mean"].as_f64().unwrap(),
        us_val["constant_velocity"]["mean"].as_f64().unwrap(),
    );
    assert!(
        fast < cv,
        "π_b {fast} m is not below constant velocity {cv} m on us_val"
    );
    let examples = m["examples"].as_array().unwrap();
    assert!(!examples.is_empty());
    for e in examples {
        assert!(out.join(e["image"].as_str().unwrap()).is_file());
    }
    // The last stage: the closed-loop table, once, in the report.
    let cl = json(&out.join("closed_loop/closed_loop.json"));
    assert_eq!(cl["region"], "de");
    assert_eq!(cl["scenes"].as_u64(), Some(20));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert_eq!(report.matches("## Closed loop").count(), 1, "{report}");
    assert!(report.contains("| governor (calibrated α) |"));
    // A rerun resumes from the cache and rewrites nothing.
    let before = std::fs::read(out.join("eval/table.csv")).unwrap();
    gvla(&["demo", "--preset", "quick", "--out", out_s, "--no-progress"]);
    assert_eq!(before, std::fs::read(out.join("eval/table.csv")).unwrap());
    let again = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert_eq!(again.matches("## Closed loop").count(), 1);
}

/// Table I without its latency columns (measured wall time varies run to run) and without
/// the latency-budget row, whose α is chosen from the measured latencies.
fn table_without_latency(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].contains("latency") && !header[i].contains("cost"))
        .collect();
    lines
        .filter(|l| !l.contains(",governor_budget,"))
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| cells[i].to_string()).collect()
        })
        .collect()
}

#[test]
fn same_seed_same_table() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("tiny.json");
    let tiny = serde_json::json!({
        "preset": "tiny", "seed": 3, "us_scenes": 40, "de_scenes": 20, "val_fraction": 0.25,
        "base": { "preset": "tiny", "model": { "d_model": 32, "n_layers": 1, "n_heads": 2,
                  "mlp_ratio": 2, "image_size": 16, "patch": 8, "max_seq": 160 },
                  "epochs": 1, "min_steps": 0, "batch_size": 16, "warmup_steps": 5, "val_max": 32 },
        "reasoner": { "train": { "epochs": 1, "min_steps": 0, "batch_size": 16, "warmup_steps": 5, "val_max": 32 } },
        "latent": null,
        "governor": { "epochs": 5, "hidden": 32 },
        "governor_scenes": 10,
        "score": { "calibration_calls": 2 },
        "examples": 1,
        "closed_loop": { "scenes": 2, "curve_rates": [], "resamples": 20, "pictures": false }
    });
    std::fs::write(&cfg, tiny.to_string()).unwrap();
    let mut tables = Vec::new();
    for run in ["a", "b"] {
        let out = dir.path().join(run);
        gvla(&[
            "demo",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-progress",
        ]);
        tables.push(table_without_latency(&out.join("eval/table.csv")));
    }
    assert_eq!(tables[0], tables[1]);
    assert_eq!(tables[0].len(), 10);
}
