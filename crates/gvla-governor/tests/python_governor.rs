//! The governor as Python sees it: the committed governors of
//! `scripts/governor/fixtures/` load, and their scores on the committed embeddings equal the
//! committed `expected.json`, which `scripts/governor/load_governor.py` (numpy only)
//! reproduces from the same files. `python-governor/` is a one-network governor written
//! before ensembles (its `governor.json` has no `members`: files of that age keep loading);
//! `python-governor-ensemble/` is a three-network ensemble, trained here on a synthetic table
//! and rewritten with `GVLA_WRITE_FIXTURES=1`. A change to the saved layout or to the
//! scoring fails here before it breaks a Python user.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_core::NoProgress;
use gvla_governor::{synthetic_scored, train_governor, Governor, GovernorConfig, SyntheticConfig};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../scripts/governor/fixtures")
        .join(name)
}

/// Retrains and rewrites the ensemble fixture (run with `GVLA_WRITE_FIXTURES=1`).
fn write_fixture() {
    let dir = fixture("python-governor-ensemble");
    let (train, test) = synthetic_scored(&SyntheticConfig {
        d: 8,
        n_train: 400,
        n_test: 6,
        ..SyntheticConfig::default()
    });
    let cfg = GovernorConfig {
        hidden: 16,
        epochs: 5,
        members: 3,
        ..GovernorConfig::default()
    };
    let (g, _) = train_governor(&train, &cfg, &NoProgress).unwrap();
    g.save(&dir).unwrap();
    let embeddings: Vec<Vec<f32>> = test.iter().map(|r| r.embedding.clone()).collect();
    let scores: Vec<f32> = embeddings.iter().map(|e| g.score(e).unwrap()).collect();
    let expected = serde_json::json!({ "embeddings": embeddings, "scores": scores });
    std::fs::write(
        dir.join("expected.json"),
        serde_json::to_string_pretty(&expected).unwrap(),
    )
    .unwrap();
}

fn scores_as_recorded(name: &str, members: usize) {
    let g = Governor::load(&fixture(name)).unwrap();
    assert_eq!(g.members(), members);
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture(name).join("expected.json")).unwrap(),
    )
    .unwrap();
    let scores = expected["scores"].as_array().unwrap();
    let embeddings = expected["embeddings"].as_array().unwrap();
    assert_eq!(scores.len(), embeddings.len());
    assert!(scores.len() >= 4);
    for (e, s) in embeddings.iter().zip(scores) {
        let e: Vec<f32> = e
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        let (got, want) = (g.score(&e).unwrap(), s.as_f64().unwrap() as f32);
        assert!(
            (got - want).abs() <= 1e-6,
            "{name}: score {got} vs recorded {want}"
        );
    }
}

#[test]
fn the_committed_governors_score_as_recorded_for_python() {
    if std::env::var_os("GVLA_WRITE_FIXTURES").is_some() {
        write_fixture();
    }
    scores_as_recorded("python-governor", 1);
    scores_as_recorded("python-governor-ensemble", 3);
}
