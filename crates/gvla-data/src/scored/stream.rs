//! Reading a scored-decisions table batch by batch (issue 16: tables larger than memory).
//! A pass holds one record batch (`FORMAT.rows_per_batch` rows) at a time, decodes only
//! the columns it asks for, and applies every check of [`read_scored`] — per batch the row
//! contract (with the embedding lengths carried from batch to batch), per part the
//! embedding length of its first row, and over the whole table part completeness and
//! unique decision ids — with the same messages naming file, row and column. The
//! whole-table [`read_scored`] is this pass collected into one vector.

use std::collections::HashSet;
use std::path::Path;

use super::meta::{check_parts, read_scored_meta};
use super::read::scan_file;
use super::source::table_files;
use super::{RowCheck, ScoredDecision};
use crate::DataError;

/// Which columns a pass over a scored table decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScoredColumns {
    /// Every column of the contract.
    All,
    /// Every column but `embedding` (its pages are never read; rows carry an empty
    /// `embedding`): the passes that need only per-decision scalars — ids, ADEs,
    /// latencies, parse flags, the latent columns — and AESOP's small `scene_embedding`.
    NoEmbedding,
}

impl ScoredColumns {
    /// Whether a pass of this kind decodes column `name`.
    pub(crate) fn decodes(self, name: &str) -> bool {
        self == Self::All || name != "embedding"
    }
}

/// Reads a scored-decisions table and checks it against the contract (module docs of
/// `scored`). `source` is one Parquet file, a folder of part files or a glob of them
/// (`source` module); the parts are read in name order and each is checked on its own
/// (errors name the part file and its row), then together: one embedding length, each
/// decision once, and, where the files say they are parts of a sharded table, every part
/// present (also when a folder or glob holds only one part: a lone part is an incomplete
/// table; a part file named on its own is read as that part).
pub fn read_scored(source: &Path) -> Result<Vec<ScoredDecision>, DataError> {
    read_scored_columns(source, ScoredColumns::All)
}

/// [`read_scored`] decoding only `columns` (with [`ScoredColumns::NoEmbedding`], a table
/// of 1 M rows at d = 2560 reads in a few hundred MB instead of 10 GB).
pub fn read_scored_columns(
    source: &Path,
    columns: ScoredColumns,
) -> Result<Vec<ScoredDecision>, DataError> {
    let mut rows = Vec::new();
    for_each_scored_batch(source, columns, |batch| {
        rows.extend(batch);
        Ok::<(), DataError>(())
    })?;
    Ok(rows)
}

/// Streams the table at `source` (as [`read_scored`] reads it) to `f`, one record batch of
/// consecutive rows at a time, in table order, decoding only `columns`. Every check of
/// [`read_scored`] applies; the table-wide ones (part completeness, unique ids) can only
/// fail after the last batch, so `f` may have seen rows of a table that is then refused:
/// a caller keeps nothing of a failed pass.
pub fn for_each_scored_batch<E: From<DataError>>(
    source: &Path,
    columns: ScoredColumns,
    mut f: impl FnMut(Vec<ScoredDecision>) -> Result<(), E>,
) -> Result<(), E> {
    let files = table_files(source)?;
    let many = files.len() > 1 || !source.is_file();
    let mut first: Option<ScoredDecision> = None;
    let mut parts = Vec::with_capacity(files.len());
    let mut ids = Ids::default();
    for file in &files {
        let mut check = RowCheck::new(columns == ScoredColumns::All);
        scan_file(file, columns, &mut |row0, batch| {
            check.check(file, row0, &batch)?;
            if let (0, Some(r)) = (row0, batch.first()) {
                match &first {
                    Some(t) => same_lengths(file, &files[0], t, r)?,
                    None => first = Some(r.clone()),
                }
            }
            if many {
                ids.insert(&batch);
            }
            f(batch)
        })?;
        if many {
            parts.push((file.clone(), read_scored_meta(file)?.part));
        }
    }
    if many {
        check_parts(source, &parts)?;
        ids.check(source)?;
    }
    Ok(())
}

/// The decision ids seen so far, and the first one seen twice (reported after the part
/// check, as the whole-table reader always did).
#[derive(Default)]
struct Ids {
    seen: HashSet<String>,
    twice: Option<String>,
}

impl Ids {
    fn insert(&mut self, batch: &[ScoredDecision]) {
        for r in batch {
            if !self.seen.insert(r.decision_id.clone()) && self.twice.is_none() {
                self.twice = Some(r.decision_id.clone());
            }
        }
    }

    /// Refuses a multi-file table in which a decision appears twice.
    fn check(&self, source: &Path) -> Result<(), DataError> {
        match &self.twice {
            Some(id) => Err(DataError::schema(
                source,
                format!("decision `{id}` is in more than one part file"),
            )),
            None => Ok(()),
        }
    }
}

/// The embedding lengths of a part's first row `r` against the table's first row.
fn same_lengths(
    f: &Path,
    first_file: &Path,
    first: &ScoredDecision,
    r: &ScoredDecision,
) -> Result<(), DataError> {
    let len = |e: Option<&Vec<f32>>| e.map(Vec::len);
    let pairs = [
        (
            "embedding",
            Some(first.embedding.len()),
            Some(r.embedding.len()),
        ),
        (
            "scene_embedding",
            len(first.scene_embedding.as_ref()),
            len(r.scene_embedding.as_ref()),
        ),
    ];
    for (column, a, b) in pairs {
        if let (Some(a), Some(b)) = (a, b) {
            if a != b {
                return Err(DataError::schema(
                    f,
                    format!(
                        "column `{column}` has length {b}, but {} has {a} (one length in \
                         every part)",
                        first_file.display()
                    ),
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::write_scored;

    fn rows(n: usize, prefix: &str) -> Vec<ScoredDecision> {
        (0..n)
            .map(|i| ScoredDecision {
                decision_id: format!("{prefix}{i}"),
                scene_id: format!("s{}", i / 7),
                region: "us".into(),
                base_ade: i as f64 * 0.01,
                slow_ade: Some(1.0),
                base_latency_ms: 3.0,
                slow_latency_ms: None,
                embedding: vec![i as f32, 1.0, -2.0],
                scene_embedding: Some(vec![0.5; 2]),
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn batches_concatenate_to_the_whole_table_and_skip_the_embedding_on_request() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        let all = rows(10_000, "d");
        write_scored(&p, &all).unwrap();
        let mut sizes = Vec::new();
        let mut got = Vec::new();
        for_each_scored_batch(&p, ScoredColumns::All, |b| {
            sizes.push(b.len());
            got.extend(b);
            Ok::<(), DataError>(())
        })
        .unwrap();
        assert_eq!(sizes, [4096, 4096, 1808]);
        assert_eq!(got, all);
        let light = read_scored_columns(&p, ScoredColumns::NoEmbedding).unwrap();
        let want: Vec<ScoredDecision> = all
            .into_iter()
            .map(|r| ScoredDecision {
                embedding: vec![],
                ..r
            })
            .collect();
        assert_eq!(light, want);
    }

    #[test]
    fn a_decision_in_two_parts_is_refused_by_the_stream_too() {
        let dir = tempfile::tempdir().unwrap();
        write_scored(&dir.path().join("a.parquet"), &rows(5, "d")).unwrap();
        write_scored(&dir.path().join("b.parquet"), &rows(3, "d")).unwrap();
        let e = for_each_scored_batch(dir.path(), ScoredColumns::NoEmbedding, |_| {
            Ok::<(), DataError>(())
        })
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("decision `d0` is in more than one part file"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_embedding_in_a_later_batch_is_named_by_its_file_row_and_skipped_without_it() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        let mut all = rows(6000, "d");
        all[5000].embedding[1] = f32::NAN;
        crate::write_scored_shard(&p, &all).unwrap();
        let e = read_scored(&p).unwrap_err().to_string();
        assert!(
            e.contains("column `embedding`, row 5000 (decision `d5000`)"),
            "{e}"
        );
        let light = read_scored_columns(&p, ScoredColumns::NoEmbedding).unwrap();
        assert_eq!(light.len(), 6000);
    }

    #[test]
    fn a_table_written_in_chunks_equals_one_written_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.parquet"), dir.path().join("b.parquet"));
        let all = rows(7000, "d");
        write_scored(&a, &all).unwrap();
        let chunks = all.chunks(3000).map(<[ScoredDecision]>::to_vec);
        let n = crate::write_scored_chunks(&b, chunks, &Default::default()).unwrap();
        assert_eq!(n, 7000);
        assert_eq!(read_scored(&b).unwrap(), read_scored(&a).unwrap());
        let mut bad = rows(7000, "d");
        bad[6500].base_ade = -1.0;
        let chunks = bad.chunks(3000).map(<[ScoredDecision]>::to_vec);
        let c = dir.path().join("c.parquet");
        let e = crate::write_scored_chunks(&c, chunks, &Default::default()).unwrap_err();
        assert!(e.to_string().contains("row 6500"), "{e}");
        assert!(!c.exists());
    }
}
