//! AUPRC (average precision) and the weighted AUROC / AP of bootstrap resamples against
//! scikit-learn, on the committed fixture of `tests/fixtures/make_auprc.py`.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use gvla_governor::{auroc, average_precision, RankedScores};
use serde_json::Value;

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn near(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < 1e-12, "{what}: {a} vs scikit-learn {b}");
}

#[test]
fn average_precision_and_weighted_metrics_equal_sklearn() {
    let f: Value = serde_json::from_str(include_str!("fixtures/auprc.json")).unwrap();
    let cases = f["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 4);
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let s = f64s(&c["scores"]);
        let y: Vec<bool> = c["labels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_bool().unwrap())
            .collect();
        let w = f64s(&c["weights"]);
        let ap = average_precision(&s, &y).unwrap();
        near(ap, c["average_precision"].as_f64().unwrap(), name);
        near(auroc(&s, &y).unwrap(), c["auroc"].as_f64().unwrap(), name);
        let r = RankedScores::new(&s, &y).unwrap();
        let (auc, ap1) = r.auroc_ap(None);
        near(auc, c["auroc"].as_f64().unwrap(), name);
        near(ap1, ap, name);
        let (wauc, wap) = r.auroc_ap(Some(&w));
        near(wauc, c["weighted_auroc"].as_f64().unwrap(), name);
        near(wap, c["weighted_average_precision"].as_f64().unwrap(), name);
    }
}
