//! Every router behind the one `Router` interface: fitted on a synthetic table through
//! `FitRouter`, saved, loaded back as `Box<dyn Router>` by `load_router` whatever its kind,
//! and scoring exactly as before the round trip.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_core::NoProgress;
use gvla_data::ScoredDecision;
use gvla_governor::{
    epsilon_90, labels, load_router, synthetic_scored, Aesop, AesopConfig, Calibration, FitRouter,
    Governor, GovernorConfig, Mahalanobis, MahalanobisConfig, Router, RouterInput, RouterKind,
    SyntheticConfig,
};

fn table() -> (Vec<ScoredDecision>, Vec<ScoredDecision>, Vec<bool>) {
    let cfg = SyntheticConfig {
        n_train: 1200,
        n_test: 200,
        d: 16,
        seed: 3,
        ..Default::default()
    };
    let (train, test) = synthetic_scored(&cfg);
    let y = labels(&train, epsilon_90(&train).unwrap());
    (train, test, y)
}

/// Saves `r`, loads it back through `load_router` and checks kind, α and every score.
fn round_trip(r: &dyn Router, test: &[ScoredDecision]) -> Box<dyn Router> {
    let dir = tempfile::tempdir().unwrap();
    r.save(dir.path()).unwrap();
    let back = load_router(dir.path()).unwrap();
    assert_eq!(back.kind(), r.kind());
    assert_eq!(back.input(), r.input());
    assert_eq!(back.dim(), r.dim());
    assert_eq!(back.calibration(), r.calibration());
    assert_eq!(back.threshold(), r.threshold());
    assert_eq!(back.name(), r.name());
    let (a, b) = (r.score_rows(test).unwrap(), back.score_rows(test).unwrap());
    assert_eq!(a, b);
    let xs = r.input().rows(test, None).unwrap();
    for (x, s) in xs.iter().zip(&a).take(20) {
        assert!((back.score(x).unwrap() - s).abs() <= 1e-5 * s.abs().max(1.0));
        assert_eq!(
            back.route(x).unwrap(),
            back.score(x).unwrap() > back.threshold()
        );
    }
    back
}

#[test]
fn every_kind_fits_saves_and_loads_back() {
    let (train, test, y) = table();
    let gcfg = GovernorConfig {
        epochs: 3,
        hidden: 16,
        ..Default::default()
    };
    let g = Governor::fit(&train, &y, &gcfg, &NoProgress).unwrap();
    assert_eq!(f64::from(g.threshold()), Router::threshold(&g));
    round_trip(&g, &test);

    let m = Mahalanobis::fit(&train, &y, &MahalanobisConfig::default(), &NoProgress).unwrap();
    assert_eq!(
        m.calibration().calibration_set,
        "training region (in-sample)"
    );
    assert!(m.calibration().achieved.fpr <= 0.05);
    round_trip(&m, &test);

    let acfg = AesopConfig {
        bank_size: 300,
        input: RouterInput::SceneEmbedding,
        ..Default::default()
    };
    let a = Aesop::fit(&train, &y, &acfg, &NoProgress).unwrap();
    assert_eq!(a.bank_size(), 300);
    assert_eq!(a.input(), RouterInput::SceneEmbedding);
    let mut back = round_trip(&a, &test);
    assert_eq!(back.kind(), RouterKind::Aesop);
    back.set_calibration(Calibration::manual(0.25, "by hand"));
    assert_eq!(back.threshold(), 0.25);
}

#[test]
fn fitting_checks_labels_and_inputs() {
    let (train, _, y) = table();
    let short = &y[..10];
    assert!(Mahalanobis::fit(&train, short, &MahalanobisConfig::default(), &NoProgress).is_err());
    let mut no_scene = train.clone();
    no_scene[5].scene_embedding = None;
    let acfg = AesopConfig {
        input: RouterInput::SceneEmbedding,
        ..Default::default()
    };
    let err = Aesop::fit(&no_scene, &y, &acfg, &NoProgress).unwrap_err();
    assert!(err.to_string().contains("scene_embedding"), "{err}");
}

#[test]
fn a_governor_directory_loads_as_a_router() {
    let (train, test, y) = table();
    let gcfg = GovernorConfig {
        epochs: 2,
        hidden: 8,
        ..Default::default()
    };
    let g = Governor::fit(&train, &y, &gcfg, &NoProgress).unwrap();
    let dir = tempfile::tempdir().unwrap();
    g.save(dir.path()).unwrap();
    // The governor's own layout: governor.json + governor.safetensors, no router.json.
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["governor.json", "governor.safetensors"]);
    let r = load_router(dir.path()).unwrap();
    assert_eq!(r.kind(), RouterKind::Governor);
    assert!(r.name().starts_with("governor(d=16"), "{}", r.name());
    let (s, _) = g.scores_and_labels(&test).unwrap();
    assert_eq!(r.score_rows(&test).unwrap(), s);
}
