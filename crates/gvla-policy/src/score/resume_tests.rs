//! Resume provenance: a run resumed from its shards equals the uninterrupted run bit for
//! bit, and shards of another dataset, other weights or other options are refused.

use crate::model::params::Params;
use crate::score::run::{score_decisions, ScoreMode, ScoreOptions};
use crate::testutil::synthetic;
use crate::tokens::codebook::Codebook;
use crate::tokens::cot::label_cot;
use crate::tokens::tokenizer::Tokenizer;
use crate::train::config::TrainConfig;
use crate::vla::micro_vla::{MicroVla, PolicyMeta};
use crate::PolicyError;
use candle_core::Device;
use gvla_core::{Horizons, NoProgress};
use gvla_data::Decision;
use std::path::Path;

/// An untrained micro VLA (weights from `seed`); its name does not depend on the seed.
pub(super) fn vla(data: &[Decision], seed: u64) -> MicroVla {
    let book = Codebook::fit(
        0.05,
        data.iter()
            .map(|d| (d.history.as_slice(), d.future.as_slice())),
    );
    let texts: Vec<String> = data.iter().map(label_cot).collect();
    let tok = Tokenizer::fit(book.len() as u32, texts.iter().map(String::as_str));
    let mut cfg = TrainConfig::tiny().model;
    cfg.vocab_size = tok.vocab_size();
    let params = Params::init(&cfg.param_specs(), seed, &Device::Cpu).unwrap();
    let meta = PolicyMeta {
        trained_slow: true,
        ..PolicyMeta::default()
    };
    MicroVla::from_parts(cfg, &params, tok, book, meta).unwrap()
}

pub(super) fn opts() -> ScoreOptions {
    let mut o = ScoreOptions {
        mode: ScoreMode::Both,
        batch: 4,
        shard_size: 8,
        calibration_calls: 2,
        ..ScoreOptions::default()
    };
    o.decode.max_reasoning_tokens = 8;
    o
}

fn score(
    p: &MicroVla,
    data: &[Decision],
    o: &ScoreOptions,
    dir: &Path,
) -> Result<(Vec<gvla_data::ScoredDecision>, crate::ScoreSummary), PolicyError> {
    score_decisions(
        p,
        None,
        data,
        &Horizons::default(),
        o,
        Some(dir),
        &NoProgress,
    )
}

#[test]
fn a_resumed_run_is_bit_identical_to_the_uninterrupted_one() {
    let data = synthetic(20, 31, 16);
    let p = vla(&data, 1);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out.parquet.parts");
    let (full, s) = score(&p, &data, &opts(), &dir).unwrap();
    assert_eq!((full.len(), s.resumed_shards), (20, 0));
    // A run killed after its first shard: the later shards never reached the disk, and
    // its temp file of the next shard is still there.
    for name in ["shard-00001.parquet", "shard-00002.parquet"] {
        std::fs::remove_file(dir.join(name)).unwrap();
    }
    let stale = dir.join(".tmp-4294967294-killed");
    std::fs::write(&stale, b"half a shard").unwrap();
    let (resumed, s2) = score(&p, &data, &opts(), &dir).unwrap();
    assert_eq!(s2.resumed_shards, 1);
    assert!(!stale.exists(), "the killed run's temp file is cleaned");
    assert_eq!(
        resumed, full,
        "resumed rows differ from the uninterrupted run"
    );
    assert_eq!(
        (s2.unparseable, s2.slow_parse_rate),
        (s.unparseable, s.slow_parse_rate)
    );
    let (again, s3) = score(&p, &data, &opts(), &dir).unwrap();
    assert_eq!(s3.resumed_shards, 3);
    assert_eq!(again, full);
}

fn refusal(
    r: Result<(Vec<gvla_data::ScoredDecision>, crate::ScoreSummary), PolicyError>,
) -> String {
    match r {
        Ok(_) => panic!("a mismatched resume was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn resume_refuses_other_decisions_weights_or_options_saying_what_changed() {
    let data = synthetic(12, 32, 16);
    let p = vla(&data, 1);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("parts");
    let (full, _) = score(&p, &data, &opts(), &dir).unwrap();
    // Another dataset with the same decision ids (one future differs).
    let mut other = data.clone();
    other[5].future[0].dx += 0.5;
    let msg = refusal(score(&p, &other, &opts(), &dir));
    assert!(
        msg.contains("the decisions") && msg.contains("--fresh"),
        "{msg}"
    );
    assert!(msg.contains(&dir.display().to_string()), "{msg}");
    // Another checkpoint of the same name.
    let q = vla(&data, 2);
    assert_eq!(crate::Policy::info(&q).name, crate::Policy::info(&p).name);
    let msg = refusal(score(&q, &data, &opts(), &dir));
    assert!(
        msg.contains("the policy") && !msg.contains("the decisions"),
        "{msg}"
    );
    // Other options.
    let mut o = opts();
    o.decode.max_reasoning_tokens = 9;
    let msg = refusal(score(&p, &data, &o, &dir));
    assert!(
        msg.contains("the options") && msg.contains("max_reasoning_tokens"),
        "{msg}"
    );
    // The refusals touched nothing: the same run still resumes to the same rows.
    let (again, s) = score(&p, &data, &opts(), &dir).unwrap();
    assert_eq!((again, s.resumed_shards), (full, 2));
}

#[test]
fn shards_of_an_older_format_are_refused() {
    let data = synthetic(6, 33, 16);
    let p = vla(&data, 1);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("parts");
    std::fs::create_dir_all(&dir).unwrap();
    // The manifest of the JSON-shard layout: name, mode and count only.
    let old = r#"{"policy":"micro-vla-base","slow_policy":null,"mode":"both","decisions":6,
        "shard_size":8,"fast_latency":{"prefill_ms":1.0,"per_token_ms":0.1,"calls":2},
        "slow_latency":null}"#;
    std::fs::write(dir.join("manifest.json"), old).unwrap();
    let msg = refusal(score(&p, &data, &opts(), &dir));
    assert!(
        msg.contains("manifest.json") && msg.contains("start over"),
        "{msg}"
    );
}

/// Batch 1 records each call's own wall time: π_b decodes 24 tokens on every decision, so
/// its modelled latency is one constant ("± 0.0"), its measured one is not; a slow attempt
/// that does not parse also carries its measured time, never the model's.
#[test]
fn batch_one_rows_carry_measured_latencies_also_where_slow_does_not_parse() {
    let data = synthetic(6, 33, 16);
    let p = vla(&data, 3);
    let model = |batch| {
        let o = ScoreOptions { batch, ..opts() };
        score_decisions(&p, None, &data, &Horizons::default(), &o, None, &NoProgress).unwrap()
    };
    let distinct = |v: Vec<f64>| {
        let mut v: Vec<u64> = v.into_iter().map(f64::to_bits).collect();
        v.sort_unstable();
        v.dedup();
        v.len()
    };
    let (batched, _) = model(4);
    assert_eq!(
        distinct(batched.iter().map(|r| r.base_latency_ms).collect()),
        1
    );
    let (single, s) = model(1);
    assert!(distinct(single.iter().map(|r| r.base_latency_ms).collect()) > 1);
    let lat = s.slow_latency.unwrap();
    let failed: Vec<_> = single
        .iter()
        .filter(|r| r.slow_parsed == Some(false))
        .collect();
    for r in &failed {
        let modelled =
            lat.prefill_ms + lat.per_token_ms * opts().decode.max_reasoning_tokens as f64;
        let slow = r.slow_latency_ms.unwrap();
        assert!(slow > r.base_latency_ms, "{}", r.decision_id);
        assert_ne!(slow.to_bits(), (modelled + r.base_latency_ms).to_bits());
    }
    assert!(!failed.is_empty(), "an untrained reasoner's output parses");
}
