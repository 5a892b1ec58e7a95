//! Fuzz target (property-based): the decisions and scored-decisions Parquet readers
//! (`load_decisions`, `read_scored`, `read_scored_shard`) on random bytes and on valid
//! files truncated, bit-flipped or spliced. Property: `Ok` or a typed `DataError`, never a
//! panic; whatever is accepted is a valid table (decisions give images or a typed error,
//! scored rows pass `validate_scored`); valid tables round-trip exactly.
//! Case counts: `gvla_fuzz` (crates/gvla-fuzz) (`GVLA_FUZZ_CASES` for a long run).
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test code: a panic is a failure.

use gvla_fuzz as fuzz;

use gvla_core::{NoProgress, Waypoint};
use gvla_data::{
    load_decisions, read_scored, read_scored_shard, simulate_to_dir, validate_scored, write_scored,
    Region, ScoredDecision, SimConfig, DECISIONS_FILE, META_FILE,
};
use proptest::prelude::*;
use std::path::Path;
use std::sync::LazyLock;

/// One simulated scene: (`meta.json`, `decisions.parquet`) bytes.
static DATASET: LazyLock<(Vec<u8>, Vec<u8>)> = LazyLock::new(|| {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SimConfig {
        raster: gvla_data::RasterConfig {
            width: 16,
            height: 16,
            ..Default::default()
        },
        ..SimConfig::default()
    };
    simulate_to_dir(&cfg, Region::De, 1, 3, dir.path(), &NoProgress).unwrap();
    let read = |f| std::fs::read(dir.path().join(f)).unwrap();
    (read(META_FILE), read(DECISIONS_FILE))
});

fn scored_row(i: usize, d: usize) -> ScoredDecision {
    let some = |b: bool, v: f64| b.then_some(v);
    ScoredDecision {
        decision_id: format!("d{i}"),
        scene_id: format!("s{}", i / 2),
        region: if i.is_multiple_of(2) { "us" } else { "de" }.into(),
        base_ade: 0.5 + i as f64,
        slow_ade: some(!i.is_multiple_of(3), 0.25 * i as f64),
        base_latency_ms: 100.0 + i as f64,
        slow_latency_ms: some(!i.is_multiple_of(3), 900.0),
        embedding: (0..d).map(|j| (i * d + j) as f32 * 0.01).collect(),
        scene_embedding: i.is_multiple_of(2).then(|| vec![i as f32, 1.0]),
        base_prefill_ms: some(i.is_multiple_of(4), 40.0),
        base_waypoints: (i == 1).then(|| vec![Waypoint::new(1.0, 2.0, 0.1); 24]),
        slow_waypoints: None,
        reasoning: (i == 2).then(|| "a pedestrian steps out; yield".into()),
        event: (i == 2).then(|| "pedestrian".into()),
        slow_parsed: (!i.is_multiple_of(3)).then_some(!i.is_multiple_of(5)),
        base_parsed: i.is_multiple_of(4).then_some(!i.is_multiple_of(8)),
        latent_ade: some(i.is_multiple_of(2), 0.125 * i as f64),
        latent_latency_ms: some(i.is_multiple_of(2), 12.5),
        latent_waypoints: None,
        latent_reasoning: None,
        latent_parsed: i.is_multiple_of(2).then_some(true),
    }
}

/// A valid scored table's rows and bytes.
static SCORED: LazyLock<(Vec<ScoredDecision>, Vec<u8>)> = LazyLock::new(|| {
    let rows: Vec<_> = (0..6).map(|i| scored_row(i, 8)).collect();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("scored.parquet");
    write_scored(&p, &rows).unwrap();
    (rows, std::fs::read(p).unwrap())
});

/// Loads `decisions` bytes as a dataset; every accepted decision's image decodes or errs.
fn check_decisions(dir: &Path, bytes: &[u8]) -> Result<(), TestCaseError> {
    std::fs::write(dir.join(META_FILE), &DATASET.0).unwrap();
    std::fs::write(dir.join(DECISIONS_FILE), bytes).unwrap();
    if let Ok(ds) = load_decisions(dir) {
        prop_assert_eq!(ds.decisions.len(), ds.meta.decisions);
        for d in &ds.decisions {
            let _ = d.image();
        }
    }
    Ok(())
}

/// Reads `bytes` as a scored table both ways; what `read_scored` accepts is valid.
fn check_scored(dir: &Path, bytes: &[u8]) -> Result<(), TestCaseError> {
    let p = dir.join("scored.parquet");
    std::fs::write(&p, bytes).unwrap();
    if let Ok(rows) = read_scored(&p) {
        prop_assert!(validate_scored(&p, &rows).is_ok());
    }
    let _ = read_scored_shard(&p);
    Ok(())
}

/// Random bytes, sometimes framed by the Parquet magic so the footer parser is reached.
fn random_parquet() -> impl Strategy<Value = Vec<u8>> {
    (
        proptest::collection::vec(any::<u8>(), 0..2048),
        any::<bool>(),
    )
        .prop_map(|(mut b, frame)| {
            if frame {
                b.splice(0..0, *b"PAR1");
                b.extend_from_slice(&(b.len() as u32 / 2).to_le_bytes());
                b.extend_from_slice(b"PAR1");
            }
            b
        })
}

proptest! {
    #![proptest_config(fuzz::config(160))]

    #[test]
    fn damaged_decisions_parquet_is_ok_or_a_typed_error(muts in fuzz::mutations(3)) {
        let dir = tempfile::tempdir().unwrap();
        check_decisions(dir.path(), &fuzz::apply(&DATASET.1, &muts))?;
    }

    #[test]
    fn damaged_scored_parquet_is_ok_or_a_typed_error(muts in fuzz::mutations(3)) {
        let dir = tempfile::tempdir().unwrap();
        check_scored(dir.path(), &fuzz::apply(&SCORED.1, &muts))?;
    }

    #[test]
    fn random_bytes_are_refused_by_both_readers(bytes in random_parquet()) {
        let dir = tempfile::tempdir().unwrap();
        check_decisions(dir.path(), &bytes)?;
        check_scored(dir.path(), &bytes)?;
        prop_assert!(read_scored(&dir.path().join("scored.parquet")).is_err());
    }

    #[test]
    fn valid_scored_tables_round_trip(n in 1usize..12, d in 1usize..16) {
        let rows: Vec<_> = (0..n).map(|i| scored_row(i, d)).collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        write_scored(&p, &rows).unwrap();
        prop_assert_eq!(read_scored(&p).unwrap(), rows);
    }
}

#[test]
fn the_valid_decisions_file_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    check_decisions(dir.path(), &DATASET.1).unwrap();
    let ds = load_decisions(dir.path()).unwrap();
    assert_eq!(ds.decisions.len(), ds.meta.decisions);
    assert!(!ds.decisions.is_empty());
}

/// Regression (found by `damaged_scored_parquet_is_ok_or_a_typed_error` at 20 000 cases):
/// three zero bytes inserted and one bit flipped gave a footer whose column chunk starts at
/// a negative offset, and the parquet reader panicked ("column start and length should not
/// be negative"). It is now a typed error naming the damaged footer.
#[test]
fn a_footer_with_a_negative_column_offset_is_a_typed_error() {
    let muts = [
        fuzz::Mutation::Insert {
            at: 5814956892594048544,
            bytes: vec![0, 0, 0],
        },
        fuzz::Mutation::FlipBit {
            at: 5576224649022221748,
            bit: 0,
        },
    ];
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("scored.parquet");
    std::fs::write(&p, fuzz::apply(&SCORED.1, &muts)).unwrap();
    let err = read_scored_shard(&p).unwrap_err();
    assert!(err.to_string().contains("scored.parquet"), "{err}");
}
