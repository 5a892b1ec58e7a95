//! Tests of the open contract: tables of part files, the file metadata, the writer's
//! codec and row groups, and tables written by the writer before them.

use super::tests::row;
use super::*;
use crate::table::Codec;
use crate::ScenePart;
use parquet::file::reader::{FileReader, SerializedFileReader};

fn rows(range: std::ops::Range<usize>) -> Vec<ScoredDecision> {
    range.map(|i| row(i, 3)).collect()
}

fn part(k: usize, n: usize) -> ScoredMeta {
    ScoredMeta {
        dataset: Some("d1".into()),
        policy: Some("micro-vla (weights 00ff)".into()),
        part: Some(ScenePart::new(k, n).unwrap()),
        ..ScoredMeta::default()
    }
}

#[test]
fn a_folder_of_parts_reads_as_the_whole_table_and_a_missing_part_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let all = rows(0..9);
    for (k, chunk) in all.chunks(3).enumerate() {
        let p = dir.path().join(ScenePart::new(k, 3).unwrap().file_name());
        write_scored_with_meta(&p, chunk, &part(k, 3)).unwrap();
    }
    assert_eq!(read_scored(dir.path()).unwrap(), all);
    let glob = dir.path().join("part-*-of-00003.parquet");
    assert_eq!(read_scored(&glob).unwrap(), all);
    let one = dir.path().join("part-00001-of-00003.parquet");
    assert_eq!(read_scored_meta(&one).unwrap(), part(1, 3));
    std::fs::remove_file(&one).unwrap();
    let e = read_scored(dir.path()).unwrap_err().to_string();
    assert!(e.contains("part(s) 1/3 missing"), "{e}");
}

#[test]
fn parts_of_different_splits_or_embedding_lengths_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.parquet");
    write_scored_with_meta(&a, &rows(0..2), &part(0, 2)).unwrap();
    let b = dir.path().join("b.parquet");
    write_scored_with_meta(&b, &rows(2..4), &part(1, 3)).unwrap();
    let e = read_scored(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("b.parquet") && e.contains("different splits"),
        "{e}"
    );
    let wide: Vec<ScoredDecision> = (2..4).map(|i| row(i, 5)).collect();
    write_scored_with_meta(&b, &wide, &part(1, 2)).unwrap();
    let e = read_scored(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("b.parquet") && e.contains("`embedding` has length 5"),
        "{e}"
    );
}

#[test]
fn the_writer_uses_zstd_and_row_groups_of_64k_rows() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big.parquet");
    let n = FORMAT.rows_per_group + 10;
    let big: Vec<ScoredDecision> = (0..n)
        .map(|i| ScoredDecision {
            decision_id: format!("d{i}"),
            embedding: vec![i as f32],
            ..ScoredDecision::default()
        })
        .collect();
    write_scored(&p, &big).unwrap();
    let r = SerializedFileReader::new(std::fs::File::open(&p).unwrap()).unwrap();
    let md = r.metadata();
    let groups: Vec<i64> = md.row_groups().iter().map(|g| g.num_rows()).collect();
    assert_eq!(groups, [65_536, 10]);
    let codec = md.row_group(0).column(0).compression();
    assert!(
        matches!(codec, parquet::basic::Compression::ZSTD(_)),
        "{codec:?}"
    );
    assert_eq!(read_scored(&p).unwrap().len(), n);
}

#[test]
fn tables_of_the_writer_before_zstd_and_metadata_still_load() {
    // The writer before the open contract: snappy, 4096-row groups, the version key only.
    let before = TableFormat {
        rows_per_group: 4096,
        codec: Codec::Snappy,
        ..FORMAT
    };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("old.parquet");
    let all = rows(0..7);
    let schema = write::to_batch(&[]).unwrap().schema();
    let batch = write::to_batch(&all).map_err(|source| DataError::Arrow {
        path: p.clone(),
        source,
    });
    before.write(&p, schema, [batch], &[]).unwrap();
    assert_eq!(read_scored(&p).unwrap(), all);
    assert_eq!(read_scored_meta(&p).unwrap(), ScoredMeta::default());
}

#[test]
fn an_untagged_uint16_embedding_is_refused_naming_file_and_column() {
    use arrow_array::builder::{ListBuilder, UInt16Builder};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("u16.parquet");
    let mut cols = super::tests::raw_cols(vec![vec![1.0]], vec![1.0]);
    let mut b = ListBuilder::new(UInt16Builder::new());
    b.values().append_value(0x3f80);
    b.append(true);
    cols[7] = ("embedding", std::sync::Arc::new(b.finish()), false);
    super::tests::write_raw(&p, cols);
    let e = read_scored(&p).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            DataError::Scored(ScoredError::WrongType {
                column: "embedding",
                ..
            })
        ) && msg.contains("u16.parquet")
            && msg.contains("bfloat16"),
        "{msg}"
    );
}

/// Not a test: the file size and read time of one table before (snappy, 4096-row groups)
/// and after (zstd, 64 Ki-row groups) — `GVLA_BENCH_SCORED=table.parquet cargo test -p
/// gvla-data --release --lib bench_zstd -- --ignored --nocapture` (BENCHMARKS.md).
#[test]
#[ignore]
fn bench_zstd_against_snappy() {
    let src = std::path::PathBuf::from(std::env::var("GVLA_BENCH_SCORED").unwrap());
    let rows = read_scored(&src).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (old, new) = (
        dir.path().join("snappy.parquet"),
        dir.path().join("zstd.parquet"),
    );
    let before = TableFormat {
        rows_per_group: 4096,
        codec: Codec::Snappy,
        ..FORMAT
    };
    let batches = rows.chunks(FORMAT.rows_per_batch).map(|c| {
        write::to_batch(c).map_err(|source| DataError::Arrow {
            path: old.clone(),
            source,
        })
    });
    before
        .write(&old, write::to_batch(&[]).unwrap().schema(), batches, &[])
        .unwrap();
    write_scored(&new, &rows).unwrap();
    for p in [&old, &new] {
        let size = std::fs::metadata(p).unwrap().len();
        let mut best = f64::INFINITY;
        for _ in 0..7 {
            let t = std::time::Instant::now();
            assert_eq!(read_scored(p).unwrap().len(), rows.len());
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        let d = rows[0].embedding.len();
        println!(
            "{}: {} rows, d = {d}: {size} bytes, read best of 7 {best:.1} ms",
            p.display(),
            rows.len()
        );
    }
}
