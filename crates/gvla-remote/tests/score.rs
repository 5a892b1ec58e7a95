//! Scoring through a remote policy, end to end against a loopback SGLang engine (the
//! library path of `gvla score --policy sglang:URL`): every row holds the engine's plan,
//! its ADE and h_last from the same call, and the slow columns; scoring the dataset in
//! four parts (`--shard k/4`) gives the unsharded table row for row.

#![allow(clippy::unwrap_used, clippy::expect_used)] // Test code: a panic is a failure.

mod engine;

use engine::{serve, Behaviour, COT, DIM};
use gvla_core::{ade, Horizons, NoProgress};
use gvla_data::{
    read_scored, synthetic_decisions, write_scored_with_meta, ScenePart, ScoredDecision,
};
use gvla_policy::{score_decisions, score_part, PartOutcome, ScoreMode, ScoreOptions};
use gvla_remote::{Engine, RemoteConfig, RemotePolicy, RemoteSpec};
use std::sync::Arc;

fn policy(url: String) -> RemotePolicy {
    let config = RemoteConfig {
        embedding_dim: DIM,
        max_concurrency: 4,
        backoff_ms: 1,
        ..RemoteConfig::default()
    };
    let spec = RemoteSpec {
        engine: Engine::Sglang,
        url,
        config,
    };
    RemotePolicy::new(spec, &Horizons::default()).unwrap()
}

/// Rows without their measured latencies (which differ between any two runs), in id order.
fn sorted(rows: Vec<ScoredDecision>) -> Vec<ScoredDecision> {
    let mut rows: Vec<_> = rows.into_iter().map(ScoredDecision::untimed).collect();
    rows.sort_by(|a, b| a.decision_id.cmp(&b.decision_id));
    rows
}

#[test]
fn scoring_through_a_remote_engine_fills_every_row_and_four_parts_equal_one_run() {
    let data = synthetic_decisions(40, 3, 16).unwrap();
    let h = Horizons::default();
    let e = Arc::new(Behaviour::default());
    let p = policy(serve(e.clone()));
    let o = ScoreOptions {
        mode: ScoreMode::Both,
        batch: 8,
        shard_size: 16,
        calibration_calls: 2,
        ..ScoreOptions::default()
    };
    let (whole, _) = score_decisions(&p, None, &data, &h, &o, None, &NoProgress).unwrap();
    assert_eq!(whole.len(), data.len());
    for r in &whole {
        let d = data.iter().find(|d| d.id == r.decision_id).unwrap();
        let plan = r.base_waypoints.as_ref().unwrap();
        assert!((ade(plan, &d.future).unwrap() - r.base_ade).abs() < 1e-9);
        // h_last depends on the decision's history (the engine's last prompt row).
        let want = 4.0 - d.history[1].dx as f32;
        assert_eq!(r.embedding.len(), DIM);
        assert!(
            (r.embedding[0] - want).abs() < 0.01,
            "{} vs {want}",
            r.embedding[0]
        );
        assert_eq!(
            (r.slow_parsed, r.reasoning.as_deref()),
            (Some(true), Some(COT))
        );
    }
    let speeds: std::collections::BTreeSet<i64> = whole
        .iter()
        .map(|r| (r.embedding[0] * 100.0) as i64)
        .collect();
    assert!(speeds.len() > 5, "h_last should differ between decisions");

    let tmp = std::env::temp_dir().join(format!("gvla-remote-score-{}", std::process::id()));
    let table = tmp.join("scored");
    std::fs::create_dir_all(&table).unwrap();
    for k in 0..4 {
        let part = ScenePart::new(k, 4).unwrap();
        let out = score_part(&p, None, &data, &h, &o, part, &table, &NoProgress).unwrap();
        if let PartOutcome::Scored {
            path, meta, rows, ..
        } = out
        {
            write_scored_with_meta(&path, &rows, &meta).unwrap();
        }
    }
    assert_eq!(sorted(read_scored(&table).unwrap()), sorted(whole));
    std::fs::remove_dir_all(&tmp).unwrap();
}
