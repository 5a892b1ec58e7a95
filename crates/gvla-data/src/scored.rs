//! The scored-decisions table: one row per decision, written by the policy scoring stage,
//! read by the governor and the evaluation.
//!
//! # Contract (Parquet, one row per decision)
//!
//! | column            | Arrow type            | null? | meaning |
//! |-------------------|-----------------------|-------|---------|
//! | `decision_id`     | utf8                  | no    | unique id of the decision |
//! | `scene_id`        | utf8                  | no    | scene it belongs to (validation splits are by scene) |
//! | `region`          | utf8                  | no    | e.g. `us` (training) or `de` (transfer) |
//! | `base_ade`        | float64               | no    | ADE of the fast base policy, metres (eq. 9), finite and ≥ 0 |
//! | `slow_ade`        | float64               | yes   | ADE of the slow policy, metres; null where it never ran |
//! | `base_latency_ms` | float64               | no    | wall time of a complete fast call (prefill + decode), ms |
//! | `slow_latency_ms` | float64               | yes   | wall time of a complete slow call, ms; null where it never ran |
//! | `embedding`       | list<float32>         | no    | h_last^(L) of the base policy; the same length d on every row, finite |
//! | `scene_embedding` | list<float32>         | yes   | scene-level embedding for AESOP; one length on every non-null row |
//! | `base_prefill_ms` | float64               | yes   | prefill share of `base_latency_ms` |
//! | `base_waypoints`  | list<float64>         | yes   | flattened `[dx0, dy0, dθ0, dx1, …]`, length a multiple of 3 |
//! | `slow_waypoints`  | list<float64>         | yes   | same layout |
//! | `reasoning`       | utf8                  | yes   | the slow policy's chain of thought |
//! | `event`           | utf8                  | yes   | generator event tag (reports only, never a router input) |
//! | `slow_parsed`     | bool                  | yes   | whether the slow output parsed; false: the slow columns hold the fallback to the base plan; null where the slow policy never ran |
//!
//! The first eight columns are required; the optional ones may be absent from the file
//! altogether (they then read as `None`). Extra columns are ignored. Reading fails, naming
//! the file, column and row, on: a missing required column, a column of the wrong type, a
//! null in a non-null column, a NaN or infinite ADE / latency / embedding value, a negative
//! ADE, or embeddings of different lengths. [`write_scored`] applies the same checks before
//! writing anything, and writes atomically (temp file in the same directory + rename), so a
//! file that exists at `path` is always a complete, valid table.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{
    BooleanBuilder, Float32Builder, Float64Builder, ListBuilder, StringBuilder,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use gvla_core::Waypoint;
use parquet::arrow::ArrowWriter;
use serde::{Deserialize, Serialize};

/// One scored decision. Required columns: `decision_id`, `scene_id`, `region`,
/// `base_ade`, `slow_ade` (nullable), `base_latency_ms`, `slow_latency_ms`, `embedding`;
/// everything else is optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ScoredDecision {
    pub decision_id: String,
    pub scene_id: String,
    pub region: String,
    /// ADE of the fast base policy, metres.
    pub base_ade: f64,
    /// ADE of the slow policy, metres; `None` where it never ran.
    pub slow_ade: Option<f64>,
    /// Wall time of a complete fast call (prefill + decode), ms.
    pub base_latency_ms: f64,
    /// Wall time of a complete slow call, ms; `None` where it never ran.
    pub slow_latency_ms: Option<f64>,
    /// h_last^(L) of the base policy.
    pub embedding: Vec<f32>,
    /// A scene-level embedding for AESOP; `None` falls back to `embedding`.
    pub scene_embedding: Option<Vec<f32>>,
    /// Prefill share of `base_latency_ms` (the part a routed decision always pays).
    pub base_prefill_ms: Option<f64>,
    pub base_waypoints: Option<Vec<Waypoint>>,
    pub slow_waypoints: Option<Vec<Waypoint>>,
    pub reasoning: Option<String>,
    /// The generator's event tag, where known (reports only; never a router input).
    pub event: Option<String>,
    /// Whether the slow policy's output parsed: `Some(false)` means the slow columns hold
    /// the fallback to the base plan (after paying for the attempt); `None` where the slow
    /// policy never ran (or the table predates the column).
    #[serde(default)]
    pub slow_parsed: Option<bool>,
}

/// Share of `rows` whose slow output parsed, over the rows where the slow policy ran
/// (`slow_parsed` is set); `None` where no row carries the flag (e.g. an older table).
pub fn slow_parse_rate(rows: &[ScoredDecision]) -> Option<f64> {
    let (mut ran, mut parsed) = (0usize, 0usize);
    for p in rows.iter().filter_map(|r| r.slow_parsed) {
        ran += 1;
        parsed += usize::from(p);
    }
    (ran > 0).then_some(parsed as f64 / ran.max(1) as f64)
}

/// Why a scored-decisions table could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ScoredError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: parquet: {source}")]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: arrow: {source}")]
    Arrow {
        path: PathBuf,
        source: arrow_schema::ArrowError,
    },
    #[error("{path}: missing required column `{column}`")]
    MissingColumn { path: PathBuf, column: &'static str },
    #[error("{path}: column `{column}` has type {found}, expected {expected}")]
    WrongType {
        path: PathBuf,
        column: &'static str,
        found: String,
        expected: &'static str,
    },
    #[error("{path}: column `{column}`, row {row}: null in a non-null column")]
    Null {
        path: PathBuf,
        column: &'static str,
        row: usize,
    },
    #[error("{path}: column `{column}`, row {row} (decision `{decision_id}`): {problem}")]
    BadValue {
        path: PathBuf,
        column: &'static str,
        row: usize,
        decision_id: String,
        problem: String,
    },
    #[error(
        "{path}: column `{column}`, row {row} (decision `{decision_id}`): length {len}, \
         but row {first_row} has length {expected} (all embeddings must have one length)"
    )]
    EmbeddingLength {
        path: PathBuf,
        column: &'static str,
        row: usize,
        decision_id: String,
        len: usize,
        expected: usize,
        first_row: usize,
    },
}

const REQUIRED: [&str; 8] = [
    "decision_id",
    "scene_id",
    "region",
    "base_ade",
    "slow_ade",
    "base_latency_ms",
    "slow_latency_ms",
    "embedding",
];

/// Rows per record batch / row group; bounds writer memory at d = 2560 (~40 MB a batch).
const BATCH_ROWS: usize = 4096;

/// Checks every row against the contract (module docs); `path` only names the file in errors.
pub fn validate_scored(path: &Path, rows: &[ScoredDecision]) -> Result<(), ScoredError> {
    let mut emb_len: Option<(usize, usize)> = None;
    let mut scene_len: Option<(usize, usize)> = None;
    for (row, r) in rows.iter().enumerate() {
        let bad = |column: &'static str, problem: String| ScoredError::BadValue {
            path: path.to_path_buf(),
            column,
            row,
            decision_id: r.decision_id.clone(),
            problem,
        };
        check_ade("base_ade", Some(r.base_ade)).map_err(|p| bad("base_ade", p))?;
        check_ade("slow_ade", r.slow_ade).map_err(|p| bad("slow_ade", p))?;
        check_ms(Some(r.base_latency_ms)).map_err(|p| bad("base_latency_ms", p))?;
        check_ms(r.slow_latency_ms).map_err(|p| bad("slow_latency_ms", p))?;
        check_ms(r.base_prefill_ms).map_err(|p| bad("base_prefill_ms", p))?;
        check_embedding(path, row, r, "embedding", &r.embedding, &mut emb_len)?;
        if let Some(s) = &r.scene_embedding {
            check_embedding(path, row, r, "scene_embedding", s, &mut scene_len)?;
        }
    }
    Ok(())
}

fn check_ade(name: &str, v: Option<f64>) -> Result<(), String> {
    match v {
        Some(x) if !x.is_finite() => Err(format!("{name} is {x} (must be finite)")),
        Some(x) if x < 0.0 => Err(format!("{name} is {x} (must be ≥ 0)")),
        _ => Ok(()),
    }
}

fn check_ms(v: Option<f64>) -> Result<(), String> {
    match v {
        Some(x) if !x.is_finite() || x < 0.0 => {
            Err(format!("latency {x} ms (must be finite, ≥ 0)"))
        }
        _ => Ok(()),
    }
}

fn check_embedding(
    path: &Path,
    row: usize,
    r: &ScoredDecision,
    column: &'static str,
    e: &[f32],
    first: &mut Option<(usize, usize)>,
) -> Result<(), ScoredError> {
    let bad = |problem: String| ScoredError::BadValue {
        path: path.to_path_buf(),
        column,
        row,
        decision_id: r.decision_id.clone(),
        problem,
    };
    if e.is_empty() {
        return Err(bad("empty embedding".into()));
    }
    if let Some(i) = e.iter().position(|x| !x.is_finite()) {
        return Err(bad(format!("element {i} is {} (must be finite)", e[i])));
    }
    match *first {
        None => *first = Some((row, e.len())),
        Some((first_row, expected)) if expected != e.len() => {
            return Err(ScoredError::EmbeddingLength {
                path: path.to_path_buf(),
                column,
                row,
                decision_id: r.decision_id.clone(),
                len: e.len(),
                expected,
                first_row,
            })
        }
        Some(_) => {}
    }
    Ok(())
}

fn schema_of(batch_cols: &[(&'static str, ArrayRef, bool)]) -> Arc<Schema> {
    Arc::new(Schema::new(
        batch_cols
            .iter()
            .map(|(n, a, nullable)| Field::new(*n, a.data_type().clone(), *nullable))
            .collect::<Vec<_>>(),
    ))
}

fn string_col<'a>(it: impl Iterator<Item = Option<&'a str>>) -> ArrayRef {
    let mut b = StringBuilder::new();
    for v in it {
        b.append_option(v);
    }
    Arc::new(b.finish())
}

fn f64_col(it: impl Iterator<Item = Option<f64>>) -> ArrayRef {
    let mut b = Float64Builder::new();
    for v in it {
        b.append_option(v);
    }
    Arc::new(b.finish())
}

fn bool_col(it: impl Iterator<Item = Option<bool>>) -> ArrayRef {
    let mut b = BooleanBuilder::new();
    for v in it {
        b.append_option(v);
    }
    Arc::new(b.finish())
}

fn f32_list_col<'a>(it: impl Iterator<Item = Option<&'a [f32]>>) -> ArrayRef {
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
        match v {
            Some(ws) => {
                for w in ws {
                    b.values().append_slice(&[w.dx, w.dy, w.dtheta]);
                }
                b.append(true);
            }
            None => b.append(false),
        }
    }
    Arc::new(b.finish())
}

fn to_batch(rows: &[ScoredDecision]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let cols: Vec<(&'static str, ArrayRef, bool)> = vec![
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
        (
            "slow_parsed",
            bool_col(rows.iter().map(|r| r.slow_parsed)),
            true,
        ),
    ];
    let schema = schema_of(&cols);
    RecordBatch::try_new(schema, cols.into_iter().map(|(_, a, _)| a).collect())
}

/// Writes `rows` to `path` as a scored-decisions Parquet table (module docs), atomically.
/// The rows are validated first; on any error nothing appears at `path`.
pub fn write_scored(path: &Path, rows: &[ScoredDecision]) -> Result<(), ScoredError> {
    validate_scored(path, rows)?;
    let io = |source| ScoredError::Io {
        path: path.to_path_buf(),
        source,
    };
    let pq = |source| ScoredError::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(io)?;
    let tmp = tempfile::NamedTempFile::new_in(&dir).map_err(io)?;
    let file = tmp.reopen().map_err(io)?;
    let schema = to_batch(&[]).map_err(|source| ScoredError::Arrow {
        path: path.to_path_buf(),
        source,
    })?;
    let mut w = ArrowWriter::try_new(file, schema.schema(), None).map_err(pq)?;
    for chunk in rows.chunks(BATCH_ROWS) {
        let batch = to_batch(chunk).map_err(|source| ScoredError::Arrow {
            path: path.to_path_buf(),
            source,
        })?;
        w.write(&batch).map_err(pq)?;
    }
    w.close().map_err(pq)?;
    // Temp files are created 0600; a table is an ordinary readable file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o644)).map_err(io)?;
    }
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}

#[path = "scored_read.rs"]
mod read;
pub use read::read_scored;

#[cfg(test)]
#[path = "scored_tests.rs"]
mod tests;
