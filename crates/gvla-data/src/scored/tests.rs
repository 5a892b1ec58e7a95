//! Tests of the scored-decisions table: round trips, the contract checks on read and write,
//! and tables written before a column or the version key existed.

use super::write::{f32_list_col, f64_col, schema_of, string_col};
use super::*;
use arrow_array::{ArrayRef, RecordBatch};
use parquet::arrow::ArrowWriter;

pub(super) fn row(i: usize, d: usize) -> ScoredDecision {
    ScoredDecision {
        decision_id: format!("d{i}"),
        scene_id: format!("s{}", i / 3),
        region: if i.is_multiple_of(2) {
            "us".into()
        } else {
            "de".into()
        },
        base_ade: 0.5 + i as f64,
        slow_ade: (!i.is_multiple_of(3)).then_some(0.25 * i as f64),
        base_latency_ms: 100.0 + i as f64,
        slow_latency_ms: (!i.is_multiple_of(3)).then_some(900.0),
        embedding: (0..d).map(|j| (i * d + j) as f32 * 0.01).collect(),
        scene_embedding: i.is_multiple_of(2).then(|| vec![i as f32, 1.0]),
        base_prefill_ms: i.is_multiple_of(4).then_some(40.0),
        base_waypoints: (i == 1).then(|| vec![Waypoint::new(1.0, 2.0, 0.1); 24]),
        slow_waypoints: None,
        reasoning: (i == 2).then(|| "a pedestrian steps out; yield".into()),
        event: (i == 2).then(|| "pedestrian".into()),
        slow_parsed: (!i.is_multiple_of(3)).then_some(!i.is_multiple_of(5)),
        base_parsed: (i != 3).then_some(i != 4),
        latent_ade: i.is_multiple_of(2).then_some(0.125 * i as f64),
        latent_latency_ms: i.is_multiple_of(2).then_some(12.5),
        latent_waypoints: (i == 2).then(|| vec![Waypoint::new(0.5, -0.25, 0.0); 24]),
        latent_reasoning: (i == 4).then(|| "lead brakes; slow down".into()),
        latent_parsed: i.is_multiple_of(2).then_some(!i.is_multiple_of(8)),
    }
}

/// Writes raw columns with arrow directly, bypassing `write_scored`'s validation.
pub(super) fn write_raw(path: &Path, cols: Vec<(&'static str, ArrayRef, bool)>) {
    let schema = schema_of(&cols);
    let batch =
        RecordBatch::try_new(schema.clone(), cols.into_iter().map(|c| c.1).collect()).unwrap();
    let f = std::fs::File::create(path).unwrap();
    let mut w = ArrowWriter::try_new(f, schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

pub(super) fn raw_cols(
    embs: Vec<Vec<f32>>,
    base_ade: Vec<f64>,
) -> Vec<(&'static str, ArrayRef, bool)> {
    let n = embs.len();
    let ids: Vec<String> = (0..n).map(|i| format!("d{i}")).collect();
    vec![
        (
            "decision_id",
            string_col(ids.iter().map(|s| Some(s.as_str()))),
            false,
        ),
        (
            "scene_id",
            string_col(ids.iter().map(|s| Some(s.as_str()))),
            false,
        ),
        ("region", string_col((0..n).map(|_| Some("us"))), false),
        ("base_ade", f64_col(base_ade.into_iter().map(Some)), false),
        ("slow_ade", f64_col((0..n).map(|_| None)), true),
        ("base_latency_ms", f64_col((0..n).map(|_| Some(1.0))), false),
        ("slow_latency_ms", f64_col((0..n).map(|_| None)), true),
        (
            "embedding",
            f32_list_col(embs.iter().map(|e| Some(e.as_slice()))),
            false,
        ),
    ]
}

#[test]
fn round_trip_keeps_every_field_across_batches() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub/scored.parquet");
    // More rows than one batch, so the row offsets across batches are exercised.
    let rows: Vec<_> = (0..FORMAT.rows_per_group + 7).map(|i| row(i, 5)).collect();
    write_scored(&path, &rows).unwrap();
    let back = read_scored(&path).unwrap();
    assert_eq!(back, rows);
}

#[test]
fn missing_column_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    let mut cols = raw_cols(vec![vec![1.0], vec![2.0]], vec![1.0, 2.0]);
    cols.retain(|c| c.0 != "slow_latency_ms");
    write_raw(&path, cols);
    let e = read_scored(&path).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::MissingColumn {
                column: "slow_latency_ms",
                ..
            })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("slow_latency_ms"));
}

#[test]
fn embedding_lengths_differ_names_column_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    write_raw(
        &path,
        raw_cols(
            vec![vec![1.0, 2.0], vec![1.0, 2.0], vec![3.0]],
            vec![1.0; 3],
        ),
    );
    let e = read_scored(&path).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::EmbeddingLength {
                column: "embedding",
                row: 2,
                len: 1,
                expected: 2,
                first_row: 0,
                ..
            })
        ),
        "{msg}"
    );
    assert!(
        msg.contains("row 2") && msg.contains("`embedding`"),
        "{msg}"
    );
}

#[test]
fn nan_ade_names_column_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    write_raw(
        &path,
        raw_cols(vec![vec![1.0]; 3], vec![1.0, 2.0, f64::NAN]),
    );
    let e = read_scored(&path).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::BadValue {
                column: "base_ade",
                row: 2,
                ..
            })
        ),
        "{e}"
    );
}

#[test]
fn wrong_type_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    let mut cols = raw_cols(vec![vec![1.0]], vec![1.0]);
    cols[3] = ("base_ade", string_col(std::iter::once(Some("1.0"))), false);
    write_raw(&path, cols);
    let e = read_scored(&path).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::WrongType {
                column: "base_ade",
                ..
            })
        ),
        "{e}"
    );
}

#[test]
fn invalid_rows_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    let mut rows = vec![row(0, 4), row(1, 4)];
    rows[1].embedding.push(0.0);
    let e = write_scored(&path, &rows).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::EmbeddingLength { row: 1, .. })
        ),
        "{e}"
    );
    rows[1].embedding.pop();
    rows[0].slow_ade = Some(f64::NAN);
    let e = write_scored(&path, &rows).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::BadValue {
                column: "slow_ade",
                row: 0,
                ..
            })
        ),
        "{e}"
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "no file, no temp file left"
    );
}

#[test]
fn slow_parsed_round_trips_and_old_tables_read_as_none() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    let rows: Vec<_> = (0..6).map(|i| row(i, 3)).collect();
    write_scored(&path, &rows).unwrap();
    let back = read_scored(&path).unwrap();
    let parsed: Vec<Option<bool>> = back.iter().map(|r| r.slow_parsed).collect();
    // Rows 0 and 3 never ran the slow policy; row 5 is a fallback (did not parse).
    assert_eq!(
        parsed,
        [None, Some(true), Some(true), None, Some(true), Some(false)]
    );
    // 3 of the 4 rows where the slow policy ran parsed.
    assert_eq!(slow_parse_rate(&back), Some(0.75));
    assert_eq!(slow_parse_rate(&back[..1]), None);
    // The fast flag likewise: row 3 carries none, row 4 is the constant-velocity fallback.
    let fast: Vec<Option<bool>> = back.iter().map(|r| r.base_parsed).collect();
    assert_eq!(
        fast,
        [
            Some(true),
            Some(true),
            Some(true),
            None,
            Some(false),
            Some(true)
        ]
    );
    assert_eq!(fast_parse_rate(&back), Some(0.8));
    // A table written before the column existed: every row reads as None.
    let old = dir.path().join("old.parquet");
    write_raw(&old, raw_cols(vec![vec![1.0], vec![2.0]], vec![1.0, 2.0]));
    assert!(read_scored(&old)
        .unwrap()
        .iter()
        .all(|r| r.slow_parsed.is_none() && r.base_parsed.is_none()));
    // The wrong type is named.
    let bad = dir.path().join("bad.parquet");
    let mut cols = raw_cols(vec![vec![1.0]], vec![1.0]);
    cols.push((
        "slow_parsed",
        string_col(std::iter::once(Some("yes"))),
        true,
    ));
    write_raw(&bad, cols);
    let e = read_scored(&bad).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::WrongType {
                column: "slow_parsed",
                ..
            })
        ),
        "{e}"
    );
}

#[test]
fn written_tables_carry_the_version_key() {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    write_scored(&path, &[row(0, 2)]).unwrap();
    let r = SerializedFileReader::new(std::fs::File::open(&path).unwrap()).unwrap();
    let kv = r.metadata().file_metadata().key_value_metadata().unwrap();
    assert!(kv
        .iter()
        .any(|k| k.key == "gvla.schema_version" && k.value.as_deref() == Some("1")));
}

#[test]
fn latent_columns_round_trip_and_older_tables_read_as_absent() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.parquet");
    let rows: Vec<_> = (0..9).map(|i| row(i, 3)).collect();
    write_scored(&path, &rows).unwrap();
    let back = read_scored(&path).unwrap();
    assert_eq!(back, rows);
    assert_eq!(back[2].latent_waypoints.as_ref().map(Vec::len), Some(24));
    assert_eq!(back[8].latent_parsed, Some(false));
    // A table written before the latent tier existed (only the required columns, as a
    // build before issue 11 writes them): every latent field reads as None.
    let old = dir.path().join("old.parquet");
    write_raw(&old, raw_cols(vec![vec![1.0], vec![2.0]], vec![1.0, 2.0]));
    for r in read_scored(&old).unwrap() {
        assert!(r.latent_ade.is_none() && r.latent_latency_ms.is_none());
        assert!(r.latent_waypoints.is_none() && r.latent_reasoning.is_none());
        assert!(r.latent_parsed.is_none());
    }
    // A non-finite latent ADE is refused on write, naming the column.
    let mut bad = rows[0].clone();
    bad.latent_ade = Some(f64::NAN);
    let e = write_scored(&dir.path().join("bad.parquet"), &[bad]).unwrap_err();
    assert!(e.to_string().contains("latent_ade"), "{e}");
}
