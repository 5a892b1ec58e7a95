//! The governor on synthetic tables with a known failure function (see `synthetic.rs`):
//! it must beat the anomaly detectors on the shifted region, and find nothing where the
//! embedding carries no signal.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_core::NoProgress;
use gvla_data::ScoredDecision;
use gvla_governor::{
    auroc, epsilon_90, labels, synthetic_scored, train_governor, Aesop, CalibrationTarget,
    Governor, GovernorConfig, Mahalanobis, SyntheticConfig,
};

fn embs(rows: &[ScoredDecision]) -> Vec<&[f32]> {
    rows.iter().map(|r| r.embedding.as_slice()).collect()
}

fn governor_auroc(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    cfg: &GovernorConfig,
) -> (Governor, f64) {
    let (g, report) = train_governor(train, cfg, &NoProgress).unwrap();
    assert!(report.best_val_auroc.is_finite());
    let (s, y) = g.scores_and_labels(test).unwrap();
    (g, auroc(&s, &y).unwrap())
}

#[test]
fn governor_beats_mahalanobis_and_aesop_on_shifted_region() {
    let (train, test) = synthetic_scored(&SyntheticConfig::default());
    let eps = epsilon_90(&train).unwrap();
    let y = labels(&test, eps);
    let (g, gov) = governor_auroc(&train, &test, &GovernorConfig::default());

    let maha = Mahalanobis::from_embeddings(&embs(&train)).unwrap();
    let maha_auc = auroc(&maha.score_batch(&embs(&test)).unwrap(), &y).unwrap();
    let nominal: Vec<&[f32]> = train
        .iter()
        .filter(|r| r.base_ade < eps)
        .map(|r| r.embedding.as_slice())
        .collect();
    let aesop = Aesop::from_bank(&nominal, 5).unwrap();
    let aesop_auc = auroc(&aesop.score_batch_grouped(&embs(&test), None).unwrap(), &y).unwrap();
    let scene: Vec<&[f32]> = train
        .iter()
        .filter(|r| r.base_ade < eps)
        .filter_map(|r| r.scene_embedding.as_deref())
        .collect();
    let test_scene: Vec<&[f32]> = test
        .iter()
        .filter_map(|r| r.scene_embedding.as_deref())
        .collect();
    let aesop_scene = Aesop::from_bank(&scene, 5).unwrap();
    let aesop_scene_auc = auroc(
        &aesop_scene.score_batch_grouped(&test_scene, None).unwrap(),
        &y,
    )
    .unwrap();
    println!("test AUROC: governor {gov:.4}, Mahalanobis {maha_auc:.4}, AESOP(embedding) {aesop_auc:.4}, AESOP(scene) {aesop_scene_auc:.4}");
    assert!(gov > 0.8, "governor AUROC {gov}");
    assert!(gov > maha_auc + 0.05 && gov > aesop_auc + 0.05 && gov > aesop_scene_auc + 0.05);

    // Save / load gives the same scores; single and batch scoring agree.
    let dir = tempfile::tempdir().unwrap();
    g.save(dir.path()).unwrap();
    let back = Governor::load(dir.path()).unwrap();
    let e = embs(&test[..200]);
    let (a, b) = (g.score_batch(&e).unwrap(), back.score_batch(&e).unwrap());
    assert_eq!(a, b);
    for (x, s) in e.iter().zip(&a) {
        assert!((back.score(x).unwrap() - s).abs() < 1e-5);
    }
    assert_eq!(back.threshold(), g.threshold());
    assert!(back.score(&[0.0; 3]).is_err());

    // Calibrating for a target FPR on the test region achieves ≤ that FPR there.
    let c = g
        .calibrate(&test, CalibrationTarget::Fpr(0.05), "test")
        .unwrap();
    assert!(
        c.achieved.fpr <= 0.05 && c.achieved.fpr > 0.04,
        "{:?}",
        c.achieved
    );
}

#[test]
fn no_signal_gives_chance_auroc() {
    let cfg = SyntheticConfig {
        signal: 0.0,
        seed: 5,
        ..Default::default()
    };
    let (train, test) = synthetic_scored(&cfg);
    let (_, gov) = governor_auroc(&train, &test, &GovernorConfig::default());
    println!("no-signal test AUROC: governor {gov:.4}");
    assert!((gov - 0.5).abs() < 0.05, "AUROC {gov} without signal");
}

#[test]
fn same_seed_same_governor() {
    let cfg = SyntheticConfig {
        n_train: 1500,
        n_test: 300,
        seed: 9,
        ..Default::default()
    };
    let (train, test) = synthetic_scored(&cfg);
    let gcfg = GovernorConfig {
        epochs: 4,
        hidden: 32,
        ..Default::default()
    };
    let (a, _) = train_governor(&train, &gcfg, &NoProgress).unwrap();
    let (b, _) = train_governor(&train, &gcfg, &NoProgress).unwrap();
    let e = embs(&test);
    assert_eq!(a.score_batch(&e).unwrap(), b.score_batch(&e).unwrap());
    let (c, _) = train_governor(&train, &GovernorConfig { seed: 1, ..gcfg }, &NoProgress).unwrap();
    assert_ne!(a.score_batch(&e).unwrap(), c.score_batch(&e).unwrap());
}
