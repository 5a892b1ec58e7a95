//! Scored tables written by other tools load: the committed fixtures of
//! `scripts/fixtures/scored_tables.py` (pyarrow's plain types, and the large, view,
//! fixed-size, float16 and bfloat16 types Polars, Spark and Ray write). The expected
//! values are recomputed here from the script's rule.

use gvla_core::Waypoint;
use gvla_data::{read_scored, ScoredDecision};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The script's `value_rows`.
fn expected() -> Vec<ScoredDecision> {
    (0..6)
        .map(|i| {
            let ran = i % 3 != 0;
            let f = i as f64;
            ScoredDecision {
                decision_id: format!("py{i}"),
                scene_id: format!("s{}", i / 2),
                region: if i % 2 == 0 { "us" } else { "de" }.into(),
                base_ade: 0.25 * f,
                slow_ade: ran.then_some(0.5 * f),
                base_latency_ms: 10.0 + f,
                slow_latency_ms: ran.then_some(100.0 + f),
                embedding: (0..4).map(|j| i as f32 + j as f32 / 8.0).collect(),
                scene_embedding: (i % 2 == 0).then(|| vec![i as f32 / 2.0, 1.0]),
                base_waypoints: (i % 2 == 0)
                    .then(|| vec![Waypoint::new(0.0, 0.5, 1.0), Waypoint::new(1.5, 2.0, 2.5)]),
                reasoning: (i == 2).then(|| "lead brakes; slow down".into()),
                slow_parsed: ran.then_some(i != 4),
                ..ScoredDecision::default()
            }
        })
        .collect()
}

#[test]
fn a_pyarrow_written_table_loads() {
    assert_eq!(
        read_scored(&fixture("pyarrow_scored.parquet")).unwrap(),
        expected()
    );
}

#[test]
fn a_polars_typed_table_loads_with_its_types_converted() {
    // large_string, string_view, float32 latencies, fixed_size_list<float16> embeddings,
    // large_list waypoints, bfloat16 scene embeddings: all exact for these values.
    let rows = read_scored(&fixture("polars_typed_scored.parquet")).unwrap();
    assert_eq!(rows, expected());
}

#[test]
fn a_glob_and_a_folder_of_foreign_files_read_as_one_table() {
    let dir = tempfile::tempdir().unwrap();
    // Two foreign tables with the same ids are one table only if the ids are unique.
    std::fs::copy(
        fixture("pyarrow_scored.parquet"),
        dir.path().join("a.parquet"),
    )
    .unwrap();
    assert_eq!(read_scored(dir.path()).unwrap(), expected());
    std::fs::copy(
        fixture("polars_typed_scored.parquet"),
        dir.path().join("b.parquet"),
    )
    .unwrap();
    let e = read_scored(&dir.path().join("*.parquet"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("decision `py0` is in more than one part file"),
        "{e}"
    );
    assert_eq!(read_scored(&dir.path().join("b*")).unwrap(), expected());
}
