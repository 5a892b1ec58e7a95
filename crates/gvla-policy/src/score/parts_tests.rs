//! Sharded scoring: the n part files of a dataset read as the table the unsharded run
//! writes, row for row; a finished part is kept on a rerun with the same inputs and
//! refused with other ones.

use crate::score::parts::{score_part, PartOutcome};
use crate::score::resume_tests::{opts, vla};
use crate::score::run::score_decisions;
use crate::testutil::synthetic;
use gvla_core::{Horizons, NoProgress};
use gvla_data::{read_scored, write_scored_with_meta, ScenePart, ScoredDecision};
use std::path::Path;

/// Rows without their latency columns (each part measures its own latency calibration, on
/// its own machine in a fleet, so only the timings may differ between runs), in id order.
fn sorted(rows: Vec<ScoredDecision>) -> Vec<ScoredDecision> {
    let mut rows: Vec<ScoredDecision> = rows.into_iter().map(ScoredDecision::untimed).collect();
    rows.sort_by(|a, b| a.decision_id.cmp(&b.decision_id));
    rows
}

fn run_part(
    p: &crate::vla::micro_vla::MicroVla,
    data: &[gvla_data::Decision],
    o: &crate::ScoreOptions,
    k: usize,
    table: &Path,
) -> PartOutcome {
    let part = ScenePart::new(k, 4).unwrap();
    let h = Horizons::default();
    let out = score_part(p, None, data, &h, o, part, table, &NoProgress).unwrap();
    if let PartOutcome::Scored {
        path, meta, rows, ..
    } = &out
    {
        write_scored_with_meta(path, rows, meta).unwrap();
    }
    out
}

#[test]
fn four_parts_equal_the_unsharded_run_row_for_row_and_rerun_by_part() {
    let data = synthetic(60, 5, 16);
    let p = vla(&data, 2);
    // One decision per forward batch: a part's batches hold other decisions than the
    // unsharded run's, and a batched forward is not bit-identical across compositions.
    let o = crate::ScoreOptions { batch: 1, ..opts() };
    let h = Horizons::default();
    let (whole, _) = score_decisions(&p, None, &data, &h, &o, None, &NoProgress).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let table = tmp.path().join("scored");
    std::fs::create_dir(&table).unwrap();
    let mut sizes = Vec::new();
    for k in 0..4 {
        match run_part(&p, &data, &o, k, &table) {
            PartOutcome::Scored { rows, .. } => sizes.push(rows.len()),
            PartOutcome::Kept { .. } => panic!("nothing to keep on the first run"),
        }
    }
    assert_eq!(sizes.iter().sum::<usize>(), data.len());
    assert!(sizes.iter().filter(|&&n| n > 0).count() >= 2, "{sizes:?}");
    let (parts, whole) = (sorted(read_scored(&table).unwrap()), sorted(whole));
    assert_eq!(parts.len(), whole.len());
    for (a, b) in parts.iter().zip(&whole) {
        assert_eq!(a.embedding, b.embedding, "{}", a.decision_id);
        assert_eq!(a, b);
    }
    // A rerun keeps a finished part with the same inputs (an empty part is rewritten)...
    let k = sizes.iter().position(|&n| n > 0).unwrap();
    assert!(matches!(
        run_part(&p, &data, &o, k, &table),
        PartOutcome::Kept { .. }
    ));
    // ...and refuses one scored with other options, naming what changed.
    let mut other = o.clone();
    other.decode.max_reasoning_tokens += 1;
    let part = ScenePart::new(k, 4).unwrap();
    let e = score_part(&p, None, &data, &h, &other, part, &table, &NoProgress).unwrap_err();
    assert!(e.to_string().contains("the options"), "{e}");
}
