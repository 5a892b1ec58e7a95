//! The Parquet core shared by the two tables (`decisions.parquet` and the scored-decisions
//! table): one set of writer properties (the table's codec, bounded row groups, a
//! schema-version key and the caller's keys in the file metadata), one atomic writer, one
//! reader that checks the version key, and one waypoint layout (a list<float64> of
//! `[dx0, dy0, dθ0, dx1, …]`).

use crate::atomic::write_atomic_with;
use crate::DataError;
use arrow_array::builder::{Float64Builder, ListBuilder};
use arrow_array::{Array, Float64Array, RecordBatch};
use arrow_schema::SchemaRef;
use gvla_core::Waypoint;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use std::path::Path;

/// File-metadata key holding a table's schema version.
pub(crate) const VERSION_KEY: &str = "gvla.schema_version";

/// What a reader does with a file that has no [`VERSION_KEY`].
#[derive(Debug, Clone, Copy)]
pub(crate) enum MissingVersion {
    /// Refuse it (the table always had the key, so its absence means a foreign file).
    Refuse,
    /// Read it as this version (tables written before the key existed).
    Assume(u32),
}

/// A table's page compression.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Codec {
    Snappy,
    /// zstd at its default level (3).
    Zstd,
}

/// One table's on-disk identity: its schema version, codec, record-batch size (what a
/// reader or writer holds in memory at once) and row-group size (a multiple of it).
#[derive(Debug, Clone, Copy)]
pub(crate) struct TableFormat {
    pub version: u32,
    pub rows_per_batch: usize,
    pub rows_per_group: usize,
    pub codec: Codec,
    pub missing_version: MissingVersion,
}

impl TableFormat {
    fn properties(&self, extra: &[(String, String)]) -> WriterProperties {
        let mut kv = vec![KeyValue::new(
            VERSION_KEY.to_string(),
            self.version.to_string(),
        )];
        kv.extend(
            extra
                .iter()
                .map(|(k, v)| KeyValue::new(k.clone(), v.clone())),
        );
        let compression = match self.codec {
            Codec::Snappy => Compression::SNAPPY,
            Codec::Zstd => Compression::ZSTD(ZstdLevel::default()),
        };
        WriterProperties::builder()
            .set_compression(compression)
            .set_max_row_group_row_count(Some(self.rows_per_group))
            .set_key_value_metadata(Some(kv))
            .build()
    }

    /// Writes `batches` (each at most `rows_per_batch` rows) to `path` atomically, with the
    /// version key and the `extra` key-value pairs in the file metadata; on any error
    /// nothing appears at `path`.
    pub fn write<I>(
        &self,
        path: &Path,
        schema: SchemaRef,
        batches: I,
        extra: &[(String, String)],
    ) -> Result<(), DataError>
    where
        I: IntoIterator<Item = Result<RecordBatch, DataError>>,
    {
        let pq = |source| DataError::Parquet {
            path: path.into(),
            source,
        };
        write_atomic_with(path, |file| {
            let mut writer =
                ArrowWriter::try_new(file, schema, Some(self.properties(extra))).map_err(pq)?;
            for batch in batches {
                writer.write(&batch?).map_err(pq)?;
            }
            writer.close().map_err(pq)?;
            Ok(())
        })
    }

    /// Opens `path`, checks its version key, and returns its Arrow schema and a reader of
    /// batches of `rows_per_batch` rows.
    pub fn open(&self, path: &Path) -> Result<(SchemaRef, Batches), DataError> {
        self.open_projected(path, &|_| true)
    }

    /// [`Self::open`] decoding only the top-level columns whose names `keep` accepts (the
    /// others' pages are never read or decompressed); the schema returned is the file's
    /// whole schema, so a caller still checks the columns it did not decode are there.
    pub fn open_projected(
        &self,
        path: &Path,
        keep: &dyn Fn(&str) -> bool,
    ) -> Result<(SchemaRef, Batches), DataError> {
        let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        let pq = |source| DataError::Parquet {
            path: path.into(),
            source,
        };
        let file_len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?;
        check_layout(path, builder.metadata(), file_len)?;
        let kv = builder.metadata().file_metadata().key_value_metadata();
        self.check_version(path, kv)?;
        let schema = builder.schema().clone();
        let roots: Vec<usize> = (0..schema.fields().len())
            .filter(|&i| keep(schema.field(i).name()))
            .collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder
            .with_projection(mask)
            .with_batch_size(self.rows_per_batch)
            .build()
            .map_err(pq)?;
        Ok((
            schema,
            Batches {
                path: path.into(),
                reader,
                broken: false,
            },
        ))
    }

    /// The file metadata's key-value pairs of `path` (its footer only), version checked.
    pub fn key_values(&self, path: &Path) -> Result<Vec<(String, String)>, DataError> {
        let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|source| {
            DataError::Parquet {
                path: path.into(),
                source,
            }
        })?;
        let kv = builder.metadata().file_metadata().key_value_metadata();
        self.check_version(path, kv)?;
        Ok(kv
            .into_iter()
            .flatten()
            .filter_map(|k| Some((k.key.clone(), k.value.clone()?)))
            .collect())
    }

    fn check_version(&self, path: &Path, kv: Option<&Vec<KeyValue>>) -> Result<(), DataError> {
        let found = kv
            .into_iter()
            .flatten()
            .find(|k| k.key == VERSION_KEY)
            .and_then(|k| k.value.clone());
        let want = self.version;
        match (found, self.missing_version) {
            (Some(v), _) if v == want.to_string() => Ok(()),
            (Some(v), _) => Err(DataError::schema(
                path,
                format!("schema version {v} is not supported (this build reads {want})"),
            )),
            (None, MissingVersion::Assume(v)) if v == want => Ok(()),
            (None, MissingVersion::Assume(v)) => Err(DataError::schema(
                path,
                format!("no `{VERSION_KEY}` key (version {v}), but this build reads {want}"),
            )),
            (None, MissingVersion::Refuse) => Err(DataError::schema(
                path,
                format!("no `{VERSION_KEY}` key: not a gvla table"),
            )),
        }
    }
}

thread_local! {
    static GUARDED_DECODE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread is inside a guarded Parquet decode, where a panic of the parquet
/// crate is caught and becomes a typed error: a binary's panic hook stays silent for it
/// (the caller reports the error), and reports every other panic as usual.
pub fn in_guarded_decode() -> bool {
    GUARDED_DECODE.with(std::cell::Cell::get)
}

/// The record batches of an opened table; errors name the file.
pub(crate) struct Batches {
    path: std::path::PathBuf,
    reader: ParquetRecordBatchReader,
    /// Set once the decoder panicked: its state is then unknown, so nothing more is read.
    broken: bool,
}

impl Iterator for Batches {
    type Item = Result<RecordBatch, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.broken {
            return None;
        }
        // The parquet crate (60.2) asserts on some damaged pages instead of returning an
        // error (fuzz crash 2 in BENCHMARKS.md: "Decoder for dict should have been set");
        // a damaged file must be a typed error naming it, never a panic of the caller.
        GUARDED_DECODE.with(|g| g.set(true));
        let next = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.reader.next()));
        GUARDED_DECODE.with(|g| g.set(false));
        match next {
            Ok(b) => b.map(|b| {
                b.map_err(|source| DataError::Arrow {
                    path: self.path.clone(),
                    source,
                })
            }),
            Err(panic) => {
                self.broken = true;
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "decoder panicked".into());
                Some(Err(DataError::schema(
                    &self.path,
                    format!("damaged Parquet data page: {what}"),
                )))
            }
        }
    }
}

/// Appends one list row: the waypoints flattened `[dx0, dy0, dθ0, dx1, …]`, or a null row.
pub(crate) fn append_waypoints(b: &mut ListBuilder<Float64Builder>, ws: Option<&[Waypoint]>) {
    match ws {
        Some(ws) => {
            for w in ws {
                b.values().append_slice(&[w.dx, w.dy, w.dtheta]);
            }
            b.append(true);
        }
        None => b.append(false),
    }
}

/// The waypoints of one list row's values: non-null (dx, dy, dθ) triples, and exactly
/// `expected` of them where a count is required. The error says what is wrong, for the
/// caller to place at its file, row and column.
pub(crate) fn unflatten_waypoints(
    values: &dyn Array,
    expected: Option<usize>,
) -> Result<Vec<Waypoint>, String> {
    let p = values
        .as_any()
        .downcast_ref::<Float64Array>()
        .ok_or_else(|| format!("items have type {}", values.data_type()))?;
    let count_ok = match expected {
        Some(n) => p.len() == 3 * n,
        None => p.len() % 3 == 0,
    };
    if !count_ok || p.null_count() > 0 {
        let want = match expected {
            Some(n) => format!("{} non-null values ({n} waypoints × 3)", 3 * n),
            None => "non-null (dx, dy, dθ) triples".to_string(),
        };
        return Err(format!(
            "expected {want}, got {} values ({} null)",
            p.len(),
            p.null_count()
        ));
    }
    Ok(p.values()
        .chunks_exact(3)
        .map(|c| Waypoint::new(c[0], c[1], c[2]))
        .collect())
}

/// Every column chunk of a footer must lie inside the file: the parquet reader asserts
/// this (a panic on a damaged footer, found by `tests/fuzz_parquet.rs`), so it is checked
/// first and a damaged file is a typed error.
fn check_layout(
    path: &Path,
    meta: &parquet::file::metadata::ParquetMetaData,
    file_len: u64,
) -> Result<(), DataError> {
    for (g, rg) in meta.row_groups().iter().enumerate() {
        for (c, col) in rg.columns().iter().enumerate() {
            let start = col
                .dictionary_page_offset()
                .unwrap_or(col.data_page_offset());
            let len = col.compressed_size();
            let inside = start >= 0
                && len >= 0
                && (start as u64)
                    .checked_add(len as u64)
                    .is_some_and(|end| end <= file_len);
            if !inside {
                return Err(DataError::schema(
                    path,
                    format!(
                        "damaged Parquet footer: row group {g}, column {c} spans bytes \
                         {start}..{start}+{len} of a {file_len}-byte file"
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
    use arrow_array::ArrayRef;
    use arrow_schema::{Field, Schema};
    use std::sync::Arc;

    fn format(missing_version: MissingVersion) -> TableFormat {
        TableFormat {
            version: 1,
            rows_per_batch: 2,
            rows_per_group: 4,
            codec: Codec::Zstd,
            missing_version,
        }
    }

    fn waypoint_batch(rows: &[Option<Vec<Waypoint>>]) -> RecordBatch {
        let mut b = ListBuilder::new(Float64Builder::new());
        for r in rows {
            append_waypoints(&mut b, r.as_deref());
        }
        let col: ArrayRef = Arc::new(b.finish());
        let schema = Schema::new(vec![Field::new("w", col.data_type().clone(), true)]);
        RecordBatch::try_new(Arc::new(schema), vec![col]).unwrap()
    }

    #[test]
    fn waypoints_round_trip_with_version_key_extra_keys_and_zstd() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let rows = vec![Some(vec![Waypoint::new(1.0, 2.0, 0.5); 3]), None];
        let batch = waypoint_batch(&rows);
        let f = format(MissingVersion::Refuse);
        f.write(
            &path,
            batch.schema(),
            [Ok(batch)],
            &[("k".into(), "v".into())],
        )
        .unwrap();
        let kv = f.key_values(&path).unwrap();
        assert!(kv.contains(&("k".to_string(), "v".to_string())), "{kv:?}");
        let (_, batches) = f.open(&path).unwrap();
        let back: Vec<RecordBatch> = batches.collect::<Result<_, _>>().unwrap();
        let list = back[0]
            .column(0)
            .as_any()
            .downcast_ref::<arrow_array::ListArray>()
            .unwrap();
        assert_eq!(
            unflatten_waypoints(&list.value(0), Some(3)).unwrap(),
            rows[0].clone().unwrap()
        );
        assert!(list.is_null(1));
        let err = unflatten_waypoints(&list.value(0), Some(2)).unwrap_err();
        assert!(err.contains("6 non-null values"), "{err}");
        // A newer version is refused, naming the file.
        let newer = TableFormat { version: 2, ..f };
        let e = newer.open(&path).err().unwrap().to_string();
        assert!(e.contains("t.parquet") && e.contains("version 1"), "{e}");
    }

    #[test]
    fn a_file_without_the_key_is_refused_or_read_as_the_assumed_version() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.parquet");
        let batch = waypoint_batch(&[None]);
        let file = std::fs::File::create(&path).unwrap();
        let mut w = ArrowWriter::try_new(file, batch.schema(), None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        let e = format(MissingVersion::Refuse).open(&path).err().unwrap();
        assert!(e.to_string().contains("not a gvla table"), "{e}");
        assert!(format(MissingVersion::Assume(1)).open(&path).is_ok());
    }
}
