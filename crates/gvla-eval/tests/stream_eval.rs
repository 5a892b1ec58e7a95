//! The streamed evaluation (`evaluate_streamed`, issue 16) against the whole-table one on
//! the same tables on disk: every number of the report identical, bit for bit.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use gvla_core::NoProgress;
use gvla_data::{read_scored, read_scored_columns, write_scored, ScoredColumns, ScoredDecision};
use gvla_eval::{evaluate, evaluate_streamed, CalibrationData, EmbeddingSources, EvalConfig};
use gvla_governor::{synthetic_scored, train_governor, GovernorConfig, SyntheticConfig};

fn light(p: &Path) -> Vec<ScoredDecision> {
    read_scored_columns(p, ScoredColumns::NoEmbedding).unwrap()
}

/// metrics.json's content without its wall time.
fn numbers(r: &gvla_eval::EvalReport) -> serde_json::Value {
    let mut v = serde_json::to_value(r).unwrap();
    v.as_object_mut().unwrap().remove("seconds");
    v
}

#[test]
fn streamed_evaluation_reports_the_whole_table_numbers_bit_for_bit() {
    let (train, test) = synthetic_scored(&SyntheticConfig {
        d: 24,
        n_train: 7000,
        n_test: 11_000,
        seed: 5,
        ..Default::default()
    });
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name);
    // Scene boundaries fall on multiples of 10 decisions.
    write_scored(&p("train.parquet"), &train[..6000]).unwrap();
    write_scored(&p("us_val.parquet"), &train[6000..]).unwrap();
    write_scored(&p("de_cal.parquet"), &test[9000..]).unwrap();
    // The test table as two parts whose record batches do not fall on 4096-row chunks.
    std::fs::create_dir(p("test")).unwrap();
    write_scored(&p("test/a.parquet"), &test[..5000]).unwrap();
    write_scored(&p("test/b.parquet"), &test[5000..9000]).unwrap();
    let gcfg = GovernorConfig {
        hidden: 16,
        epochs: 3,
        ..Default::default()
    };
    let (gov, _) = train_governor(&train[..6000], &gcfg, &NoProgress).unwrap();
    let cfg = EvalConfig {
        measure_router_cost: false,
        bootstrap: 40,
        ..Default::default()
    };
    let (tr, te) = (
        read_scored(&p("train.parquet")).unwrap(),
        read_scored(&p("test")).unwrap(),
    );
    let (va, dc) = (
        read_scored(&p("us_val.parquet")).unwrap(),
        read_scored(&p("de_cal.parquet")).unwrap(),
    );
    let whole = CalibrationData {
        us_val: Some(&va),
        de_cal: Some(&dc),
    };
    let want = evaluate(&tr, &te, &gov, &whole, &cfg).unwrap();
    let (ltr, lte) = (light(&p("train.parquet")), light(&p("test")));
    let (lva, ldc) = (light(&p("us_val.parquet")), light(&p("de_cal.parquet")));
    assert!(ltr.iter().all(|r| r.embedding.is_empty()));
    let streamed = CalibrationData {
        us_val: Some(&lva),
        de_cal: Some(&ldc),
    };
    let (train_p, test_p, va_p, dc_p) = (
        p("train.parquet"),
        p("test"),
        p("us_val.parquet"),
        p("de_cal.parquet"),
    );
    let sources = EmbeddingSources {
        train: &train_p,
        test: &test_p,
        us_val: Some(&va_p),
        de_cal: Some(&dc_p),
    };
    let got = evaluate_streamed(&ltr, &lte, &gov, &streamed, sources, &cfg).unwrap();
    assert!(got.strategies.len() >= 10, "{}", got.strategies.len());
    assert_eq!(numbers(&got), numbers(&want));
}
