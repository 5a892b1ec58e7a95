//! Writing a scored-decisions table (the contract is in the parent module's docs).

use super::{validate_scored, RowCheck, ScoredDecision, ScoredMeta, FORMAT};
use crate::table::append_waypoints;
use crate::DataError;
use arrow_array::builder::{
    BooleanBuilder, Float32Builder, Float64Builder, ListBuilder, StringBuilder,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use gvla_core::Waypoint;
use std::path::Path;
use std::sync::Arc;

pub(super) fn schema_of(batch_cols: &[(&'static str, ArrayRef, bool)]) -> Arc<Schema> {
    Arc::new(Schema::new(
        batch_cols
            .iter()
            .map(|(n, a, nullable)| Field::new(*n, a.data_type().clone(), *nullable))
            .collect::<Vec<_>>(),
    ))
}

pub(super) fn string_col<'a>(it: impl Iterator<Item = Option<&'a str>>) -> ArrayRef {
    let mut b = StringBuilder::new();
    for v in it {
        b.append_option(v);
    }
    Arc::new(b.finish())
}

pub(super) fn f64_col(it: impl Iterator<Item = Option<f64>>) -> ArrayRef {
    let mut b = Float64Builder::new();
    for v in it {
        b.append_option(v);
    }
    Arc::new(b.finish())
}

pub(super) fn bool_col(it: impl Iterator<Item = Option<bool>>) -> ArrayRef {
    let mut b = BooleanBuilder::new();
    for v in it {
        b.append_option(v);
    }
    Arc::new(b.finish())
}

pub(super) fn f32_list_col<'a>(it: impl Iterator<Item = Option<&'a [f32]>>) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    let mut b = ListBuilder::new(Float32Builder::new()).with_field(item);
    for v in it {
        match v {
            Some(xs) => {
                b.values().append_slice(xs);
                b.append(true);
            }
            None => b.append(false),
        }
    }
    Arc::new(b.finish())
}

fn waypoint_col<'a>(it: impl Iterator<Item = Option<&'a [Waypoint]>>) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float64, false));
    let mut b = ListBuilder::new(Float64Builder::new()).with_field(item);
    for v in it {
        append_waypoints(&mut b, v);
    }
    Arc::new(b.finish())
}

/// The latent tier's optional columns (issue 11).
fn latent_cols(rows: &[ScoredDecision]) -> Vec<(&'static str, ArrayRef, bool)> {
    vec![
        (
            "latent_ade",
            f64_col(rows.iter().map(|r| r.latent_ade)),
            true,
        ),
        (
            "latent_latency_ms",
            f64_col(rows.iter().map(|r| r.latent_latency_ms)),
            true,
        ),
        (
            "latent_waypoints",
            waypoint_col(rows.iter().map(|r| r.latent_waypoints.as_deref())),
            true,
        ),
        (
            "latent_reasoning",
            string_col(rows.iter().map(|r| r.latent_reasoning.as_deref())),
            true,
        ),
        (
            "latent_parsed",
            bool_col(rows.iter().map(|r| r.latent_parsed)),
            true,
        ),
    ]
}

/// Whether the slow and the fast outputs parsed (`slow_parsed`, `base_parsed`).
fn parsed_cols(rows: &[ScoredDecision]) -> [(&'static str, ArrayRef, bool); 2] {
    [
        (
            "slow_parsed",
            bool_col(rows.iter().map(|r| r.slow_parsed)),
            true,
        ),
        (
            "base_parsed",
            bool_col(rows.iter().map(|r| r.base_parsed)),
            true,
        ),
    ]
}

pub(super) fn to_batch(rows: &[ScoredDecision]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let mut cols: Vec<(&'static str, ArrayRef, bool)> = vec![
        (
            "decision_id",
            string_col(rows.iter().map(|r| Some(r.decision_id.as_str()))),
            false,
        ),
        (
            "scene_id",
            string_col(rows.iter().map(|r| Some(r.scene_id.as_str()))),
            false,
        ),
        (
            "region",
            string_col(rows.iter().map(|r| Some(r.region.as_str()))),
            false,
        ),
        (
            "base_ade",
            f64_col(rows.iter().map(|r| Some(r.base_ade))),
            false,
        ),
        ("slow_ade", f64_col(rows.iter().map(|r| r.slow_ade)), true),
        (
            "base_latency_ms",
            f64_col(rows.iter().map(|r| Some(r.base_latency_ms))),
            false,
        ),
        (
            "slow_latency_ms",
            f64_col(rows.iter().map(|r| r.slow_latency_ms)),
            true,
        ),
        (
            "embedding",
            f32_list_col(rows.iter().map(|r| Some(r.embedding.as_slice()))),
            false,
        ),
        (
            "scene_embedding",
            f32_list_col(rows.iter().map(|r| r.scene_embedding.as_deref())),
            true,
        ),
        (
            "base_prefill_ms",
            f64_col(rows.iter().map(|r| r.base_prefill_ms)),
            true,
        ),
        (
            "base_waypoints",
            waypoint_col(rows.iter().map(|r| r.base_waypoints.as_deref())),
            true,
        ),
        (
            "slow_waypoints",
            waypoint_col(rows.iter().map(|r| r.slow_waypoints.as_deref())),
            true,
        ),
        (
            "reasoning",
            string_col(rows.iter().map(|r| r.reasoning.as_deref())),
            true,
        ),
        (
            "event",
            string_col(rows.iter().map(|r| r.event.as_deref())),
            true,
        ),
    ];
    cols.extend(parsed_cols(rows));
    cols.extend(latent_cols(rows));
    let schema = schema_of(&cols);
    RecordBatch::try_new(schema, cols.into_iter().map(|(_, a, _)| a).collect())
}

/// Writes `rows` to `path` as a scored-decisions Parquet table (module docs), atomically.
/// The rows are validated first; on any error nothing appears at `path`.
pub fn write_scored(path: &Path, rows: &[ScoredDecision]) -> Result<(), DataError> {
    write_scored_with_meta(path, rows, &ScoredMeta::default())
}

/// [`write_scored`] with the table's provenance in its file metadata (`meta` module).
pub fn write_scored_with_meta(
    path: &Path,
    rows: &[ScoredDecision],
    meta: &ScoredMeta,
) -> Result<(), DataError> {
    validate_scored(path, rows)?;
    write_rows(path, rows, &meta.to_kv())
}

/// Writes `rows` in the table's columns, atomically, without the row contract: the
/// partial rows of a resumable scoring run (a slow-only shard has no embedding yet). Binary
/// Parquet, so [`super::read_scored_shard`] returns every float bit for bit (a resumed run
/// equals an uninterrupted one).
pub fn write_scored_shard(path: &Path, rows: &[ScoredDecision]) -> Result<(), DataError> {
    write_rows(path, rows, &[])
}

fn write_rows(
    path: &Path,
    rows: &[ScoredDecision],
    kv: &[(String, String)],
) -> Result<(), DataError> {
    let arrow = |source| DataError::Arrow {
        path: path.into(),
        source,
    };
    let schema = to_batch(&[]).map_err(arrow)?.schema();
    let batches = rows
        .chunks(FORMAT.rows_per_batch)
        .map(|chunk| to_batch(chunk).map_err(arrow));
    FORMAT.write(path, schema, batches, kv)
}

/// [`write_scored_with_meta`] of rows that arrive in chunks, for a table larger than
/// memory: each chunk is checked against the row contract as it comes (row numbers and
/// embedding lengths carry over from chunk to chunk) and written in record batches, so
/// only one chunk is held; atomic as well (an error leaves nothing at `path`). Returns the
/// number of rows written.
pub fn write_scored_chunks<I>(path: &Path, chunks: I, meta: &ScoredMeta) -> Result<usize, DataError>
where
    I: IntoIterator<Item = Vec<ScoredDecision>>,
{
    let arrow = |source| DataError::Arrow {
        path: path.into(),
        source,
    };
    let schema = to_batch(&[]).map_err(arrow)?.schema();
    let mut check = RowCheck::new(true);
    let mut n = 0usize;
    let batches = chunks.into_iter().flat_map(|chunk| {
        let checked = check.check(path, n, &chunk);
        n += chunk.len();
        match checked {
            Err(e) => vec![Err(e)],
            Ok(()) => chunk
                .chunks(FORMAT.rows_per_batch)
                .map(|c| to_batch(c).map_err(arrow))
                .collect(),
        }
    });
    FORMAT.write(path, schema, batches, &meta.to_kv())?;
    Ok(n)
}
