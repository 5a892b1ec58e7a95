//! `gvla policy inspect` on the Qwen3-VL conformance fixture: the JSON report carries the
//! tokens and grid transformers recorded; a bad checkpoint spec is a clear error. And the
//! whole pipeline on the same tiny random checkpoint (`qwen3vl:DIR`): score → governor train
//! → eval → serve one request, where every fast and slow text is unparseable by design.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

mod common;

use common::gvla_ok;
use gvla_data::ScoredDecision;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scripts/qwen3vl/fixture")
}

#[test]
fn inspect_reports_what_transformers_recorded() {
    let f = fixture();
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.join("expected.json")).unwrap()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(["policy", "inspect", "--json", "--top", "3", "--prompt"])
        .arg(expected["prompt"].as_str().unwrap())
        .arg("--policy")
        .arg(format!("qwen3vl:{}", f.join("checkpoint").display()))
        .arg("--image")
        .arg(f.join("image.png"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["token_ids"], expected["input_ids"]);
    assert_eq!(r["image_grid_thw"], expected["image_grid_thw"]);
    assert_eq!(r["position_ids"], expected["position_ids"]);
    assert_eq!(r["h_last"].as_array().unwrap().len(), 64);
    assert_eq!(r["top_logits"].as_array().unwrap().len(), 3);

    let bad = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args([
            "policy",
            "inspect",
            "--prompt",
            "x",
            "--policy",
            "qwen3vl:/nonexistent/ckpt",
            "--image",
        ])
        .arg(f.join("image.png"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("/nonexistent/ckpt/config.json"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

fn checkpoint_spec() -> String {
    format!("qwen3vl:{}", fixture().join("checkpoint").display())
}

fn hidden_size() -> usize {
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture().join("checkpoint/config.json")).unwrap(),
    )
    .unwrap();
    cfg["text_config"]["hidden_size"].as_u64().unwrap() as usize
}

/// Scores one side of the scene split of `us` in both modes, one decision per call (so each
/// row carries its measured times and the latency model needs no calibration calls).
fn score(d: &Path, split: &str, out: &str) -> Vec<ScoredDecision> {
    let spec = checkpoint_spec();
    let text = gvla_ok(
        &[
            "score",
            "--policy",
            &spec,
            "--mode",
            "both",
            "--data",
            "us",
            "--out",
            out,
            "--split",
            split,
            "--val-frac",
            "0.5",
            "--batch",
            "1",
            "--calibration-calls",
            "0",
            "--max-reasoning-tokens",
            "4",
            "--no-progress",
        ],
        d,
    );
    // The random model's text never follows the contract, and the run says so.
    assert!(text.contains("fast outputs parsed: 0.0%"), "{text}");
    assert!(text.contains("slow outputs parsed: 0.0%"), "{text}");
    gvla_data::read_scored(&d.join(out)).unwrap()
}

/// The fast-fallback rule on every row: the constant-velocity plan of the decision's
/// history, the policy's own h_last as the embedding, and the slow columns falling back to it.
fn check_fallback_rows(d: &Path, rows: &[ScoredDecision]) {
    let data = gvla_data::load_decisions(&d.join("us")).unwrap();
    let steps = data.meta.horizons.future_steps;
    for r in rows {
        let dec = data
            .decisions
            .iter()
            .find(|x| x.id == r.decision_id)
            .unwrap();
        let cv = gvla_policy::constant_velocity(&dec.history, steps);
        assert_eq!(r.base_parsed, Some(false));
        assert_eq!(r.slow_parsed, Some(false));
        assert_eq!(r.base_waypoints.as_ref(), Some(&cv));
        assert_eq!(r.base_ade, gvla_core::ade(&cv, &dec.future).unwrap());
        assert_eq!(r.slow_ade, Some(r.base_ade));
        assert_eq!(r.embedding.len(), hidden_size());
        assert!(r.base_latency_ms > 0.0 && r.slow_latency_ms.unwrap() > r.base_latency_ms);
    }
    // h_last depends on the decision: the governor sees different inputs.
    assert_ne!(rows[0].embedding, rows[1].embedding);
}

/// `gvla serve` on an ephemeral port; returns the child and its base URL.
fn serve(d: &Path) -> (std::process::Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(["serve", "--policy", &checkpoint_spec(), "--governor", "gov"])
        .args(["--addr", "127.0.0.1:0", "--max-reasoning-tokens", "4"])
        .current_dir(d)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let url = loop {
        let line = lines
            .next()
            .expect("gvla serve exited before listening")
            .unwrap();
        if let Some(u) = line.split("listening on ").nth(1) {
            break u.trim().to_string();
        }
    };
    // Keep draining the log so the server never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    (child, url)
}

#[test]
fn score_govern_eval_serve_on_the_tiny_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 6 scenes of 6 s, 4 decisions each, plans of 4 waypoints (a 96-token fast budget, so the
    // random model's text stays short). Seed 7: the governor's scene split of the 16
    // training rows gets a long-tail row on both sides (its validation needs both classes).
    std::fs::write(
        d.join("sim.json"),
        r#"{"horizons": {"future_steps": 4}, "scene_s": 6}"#,
    )
    .unwrap();
    gvla_ok(
        &[
            "sim", "--region", "us", "--scenes", "6", "--seed", "7", "--config", "sim.json",
            "--out", "us", "--quiet",
        ],
        d,
    );
    let train = score(d, "train", "train.parquet");
    let test = score(d, "val", "test.parquet");
    check_fallback_rows(d, &train);
    check_fallback_rows(d, &test);

    gvla_ok(
        &[
            "governor",
            "train",
            "--scored",
            "train.parquet",
            "--out",
            "gov",
            "--epochs",
            "3",
            "--hidden",
            "16",
            "--quiet",
        ],
        d,
    );
    let gov: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("gov/governor.json")).unwrap()).unwrap();
    assert_eq!(gov["d"].as_u64(), Some(hidden_size() as u64), "{gov}");

    let text = gvla_ok(
        &[
            "eval",
            "--train",
            "train.parquet",
            "--test",
            "test.parquet",
            "--governor",
            "gov",
            "--out",
            "rep",
            "--quiet",
        ],
        d,
    );
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("rep/metrics.json")).unwrap()).unwrap();
    assert_eq!(m["fast_parse_rate"].as_f64(), Some(0.0), "{m}");
    assert_eq!(m["slow_parse_rate"].as_f64(), Some(0.0), "{m}");
    assert!(
        text.contains("Fast outputs that parsed on the test set: 0.0%")
            && text.contains("WARNING: only 0.0% of the base policy's fast outputs parsed"),
        "{text}"
    );

    let (mut child, url) = serve(d);
    let data = gvla_data::load_decisions(&d.join("us")).unwrap();
    let dec = &data.decisions[0];
    let body = gvla_server::plan_request_json(
        &dec.image_png,
        &dec.history,
        gvla_hybrid::RouteMode::Slow,
        None,
    );
    let resp = reqwest::blocking::Client::new()
        .post(format!("{url}/v1/plan"))
        .json(&body)
        .send();
    child.kill().unwrap();
    child.wait().unwrap();
    let resp = resp.unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let a: serde_json::Value = resp.json().unwrap();
    // Slow did not parse, nor did the fast plan it falls back to: the constant-velocity plan.
    assert_eq!(a["fallback"]["reason"], "fast_unparseable", "{a}");
    let detail = a["fallback"]["detail"].as_str().unwrap();
    assert!(
        detail.contains("slow: ") && detail.contains("; fast: "),
        "{detail}"
    );
    assert_eq!(a["mode_used"], "fast");
    // The service plans on its own horizons (24 waypoints), not the dataset's.
    let steps = gvla_server::ServerConfig::default().horizons.future_steps;
    let cv = gvla_policy::constant_velocity(&dec.history, steps);
    let got: Vec<[f64; 3]> = serde_json::from_value(a["waypoints"].clone()).unwrap();
    let want: Vec<[f64; 3]> = cv.iter().map(|w| [w.dx, w.dy, w.dtheta]).collect();
    assert_eq!(got, want);
    assert!(a["score"].as_f64().unwrap().is_finite());
}
