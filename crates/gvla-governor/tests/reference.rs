//! Metrics against scikit-learn / numpy on the committed fixtures of
//! `scripts/governor/make_fixtures.py`.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_governor::{roc_curve, Aesop, Mahalanobis};
use serde_json::Value;

fn fixture() -> Value {
    serde_json::from_str(include_str!(
        "../../../scripts/governor/fixtures/reference.json"
    ))
    .unwrap()
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn rows(v: &Value) -> Vec<Vec<f32>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| f64s(r).into_iter().map(|x| x as f32).collect())
        .collect()
}

fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "{what}[{i}]: {x} vs {y}"
        );
    }
}

#[test]
fn roc_points_and_auroc_equal_sklearn() {
    let f = fixture();
    for name in ["roc_continuous", "roc_tied"] {
        let c = &f[name];
        let s = f64s(&c["scores"]);
        let y: Vec<bool> = c["labels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_bool().unwrap())
            .collect();
        let roc = roc_curve(&s, &y).unwrap();
        close(&roc.fpr, &f64s(&c["fpr"]), 1e-12, name);
        close(&roc.tpr, &f64s(&c["tpr"]), 1e-12, name);
        assert!(roc.thresholds[0].is_infinite());
        close(
            &roc.thresholds[1..],
            &f64s(&c["thresholds_finite"]),
            1e-12,
            name,
        );
        assert!(
            (roc.auc() - c["auroc"].as_f64().unwrap()).abs() < 1e-12,
            "{name} AUROC"
        );
    }
}

#[test]
fn percentiles_equal_numpy() {
    let f = fixture();
    let p = &f["percentiles"];
    let xs = f64s(&p["values"]);
    let got: Vec<f64> = f64s(&p["q"])
        .into_iter()
        .map(|q| gvla_core::percentile(&xs, q).unwrap())
        .collect();
    close(&got, &f64s(&p["p"]), 1e-12, "percentiles");
    let rows: Vec<gvla_data::ScoredDecision> = xs
        .iter()
        .map(|&a| gvla_data::ScoredDecision {
            base_ade: a,
            ..Default::default()
        })
        .collect();
    let e90 = gvla_governor::epsilon_90(&rows).unwrap();
    assert!((e90 - f64s(&p["p"])[3]).abs() < 1e-12);
}

#[test]
fn mahalanobis_equals_sklearn_ledoit_wolf() {
    let f = fixture();
    let m = &f["mahalanobis"];
    let train = rows(&m["train"]);
    let test = rows(&m["test"]);
    let tr: Vec<&[f32]> = train.iter().map(|r| r.as_slice()).collect();
    let te: Vec<&[f32]> = test.iter().map(|r| r.as_slice()).collect();
    let maha = Mahalanobis::from_embeddings(&tr).unwrap();
    assert!((maha.stats().shrinkage - m["shrinkage"].as_f64().unwrap()).abs() < 1e-9);
    let want = f64s(&m["sq_dist"]);
    close(&maha.score_batch(&te).unwrap(), &want, 1e-9, "batch");
    let single: Vec<f64> = te.iter().map(|r| maha.score(r).unwrap()).collect();
    close(&single, &want, 1e-9, "single");
}

#[test]
fn aesop_equals_numpy_knn_cosine() {
    let f = fixture();
    let a = &f["aesop"];
    let bank = rows(&a["bank"]);
    let q = rows(&a["queries"]);
    let b: Vec<&[f32]> = bank.iter().map(|r| r.as_slice()).collect();
    let qs: Vec<&[f32]> = q.iter().map(|r| r.as_slice()).collect();
    let aesop = Aesop::from_bank(&b, a["k"].as_u64().unwrap() as usize).unwrap();
    let want = f64s(&a["score"]);
    close(
        &aesop.score_batch_grouped(&qs, None).unwrap(),
        &want,
        1e-5,
        "batch",
    );
    let single: Vec<f64> = qs.iter().map(|r| aesop.score(r).unwrap()).collect();
    close(&single, &want, 1e-5, "single");
}
