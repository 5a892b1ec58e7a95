//! Scoring: columns filled per mode, baselines through the default batch path, resume
//! from shards, and the slow-only merge.

use crate::baselines::ConstantVelocity;
use crate::score::run::{score_decisions, ScoreMode, ScoreOptions};
use crate::score::summary::merge_slow;
use crate::testutil::synthetic;
use crate::train::config::TrainConfig;
use crate::vla::micro_vla::MicroVla;
use gvla_core::Horizons;

#[test]
fn scores_both_modes_resumes_from_shards_and_merges() {
    let train = synthetic(96, 21, 16);
    let val = synthetic(20, 22, 16);
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        epochs: 1,
        ..TrainConfig::tiny()
    };
    crate::train_base(
        &cfg,
        &gvla_core::Horizons::default(),
        &train,
        &val,
        &dir.path().join("m"),
        &gvla_core::NoProgress,
    )
    .unwrap();
    let vla = MicroVla::load(&dir.path().join("m")).unwrap();
    let opts = ScoreOptions {
        mode: ScoreMode::Both,
        batch: 4,
        shard_size: 8,
        calibration_calls: 2,
        ..ScoreOptions::default()
    };
    let shards = dir.path().join("parts");
    let (rows, s) = score_decisions(
        &vla,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &opts,
        Some(&shards),
        &gvla_core::NoProgress,
    )
    .unwrap();
    assert_eq!(rows.len(), 20);
    assert_eq!(s.resumed_shards, 0);
    assert!(s.fast_latency.prefill_ms > 0.0 && s.fast_latency.calls == 2);
    for (r, d) in rows.iter().zip(&val) {
        assert_eq!(r.decision_id, d.id);
        assert_eq!(r.embedding.len(), vla.config().d_model);
        assert_eq!(
            r.scene_embedding.as_ref().unwrap().len(),
            vla.config().d_model
        );
        assert!(r.slow_ade.is_some() && r.slow_latency_ms.is_some());
        let w = r.base_waypoints.as_ref().unwrap();
        assert!((gvla_core::ade(w, &d.future).unwrap() - r.base_ade).abs() < 1e-12);
        assert!(r.base_latency_ms > r.base_prefill_ms.unwrap());
    }
    // A rerun reads every finished shard instead of recomputing.
    let (again, s2) = score_decisions(
        &vla,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &opts,
        Some(&shards),
        &gvla_core::NoProgress,
    )
    .unwrap();
    assert_eq!(s2.resumed_shards, 3);
    // Binary shards: every float bit for bit.
    assert_eq!(again, rows);
    // A different mode must not reuse these shards.
    let fast = ScoreOptions {
        mode: ScoreMode::Fast,
        ..opts.clone()
    };
    assert!(score_decisions(
        &vla,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &fast,
        Some(&shards),
        &gvla_core::NoProgress
    )
    .is_err());
    // Fast table + slow-only table merged = the both-modes table's slow columns.
    let (mut f, _) = score_decisions(
        &vla,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &fast,
        None,
        &gvla_core::NoProgress,
    )
    .unwrap();
    let slow = ScoreOptions {
        mode: ScoreMode::Slow,
        ..opts.clone()
    };
    let (s_rows, _) = score_decisions(
        &vla,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &slow,
        None,
        &gvla_core::NoProgress,
    )
    .unwrap();
    merge_slow(&mut f, &s_rows).unwrap();
    for (a, b) in f.iter().zip(&rows) {
        assert!(a.slow_ade == b.slow_ade, "{}", a.decision_id);
        assert!(a.slow_waypoints == b.slow_waypoints, "{}", a.decision_id);
    }
}

#[test]
fn baselines_score_through_the_default_batch_path() {
    let val = synthetic(10, 23, 16);
    let cv = ConstantVelocity::new(Horizons::default());
    let opts = ScoreOptions {
        batch: 1,
        calibration_calls: 1,
        ..ScoreOptions::default()
    };
    let (rows, s) = score_decisions(
        &cv,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &opts,
        None,
        &gvla_core::NoProgress,
    )
    .unwrap();
    assert_eq!(rows.len(), 10);
    assert!(rows
        .iter()
        .all(|r| r.slow_ade.is_none() && r.embedding.len() == 24));
    assert!((s.base_ade_mean - crate::cv_ade(&val)).abs() < 1e-12);
    let both = ScoreOptions {
        mode: ScoreMode::Both,
        ..opts
    };
    assert!(score_decisions(
        &cv,
        None,
        &val,
        &gvla_core::Horizons::default(),
        &both,
        None,
        &gvla_core::NoProgress
    )
    .is_err());
}

/// The summary's long tail is the one it is given (the training region's ε_90), not the
/// scored table's own 90th percentile, and without one it reports none.
#[test]
fn the_summary_long_tail_is_the_training_regions() {
    let rows: Vec<gvla_data::ScoredDecision> = (0..20)
        .map(|i| gvla_data::ScoredDecision {
            decision_id: format!("de-{i}"),
            base_ade: 1.0 + i as f64,
            slow_ade: Some(0.5 + i as f64),
            ..Default::default()
        })
        .collect();
    let mut s = crate::ScoreSummary::default();
    crate::score::summary::finish_summary(&rows, &mut s);
    assert_eq!((s.long_tail_threshold, s.long_tail_n), (None, 0));
    // ε_90 of a training region where this table's decisions are harder: 10 of 20 in it,
    // where the table's own 90th percentile would hold 2.
    s.set_long_tail(&rows, gvla_core::LongTail::new(10.5));
    assert_eq!(s.long_tail_threshold, Some(10.5));
    assert_eq!(s.long_tail_n, 10);
    assert_eq!(s.long_tail_base_ade, Some(15.5));
    assert_eq!(s.long_tail_slow_ade, Some(15.0));
}
