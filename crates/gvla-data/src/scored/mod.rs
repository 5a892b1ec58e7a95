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
//! | `base_parsed`     | bool                  | yes   | whether the fast output parsed; false: the base columns hold the constant-velocity fallback (`base_ade` its ADE, `embedding` still the policy's h_last); null where the scorer predates the flag |
//! | `latent_ade`      | float64               | yes   | ADE of the latent tier π_z (issue 11), metres; null where it never ran |
//! | `latent_latency_ms` | float64             | yes   | wall time of a complete latent call (prefill, M latent steps, one parallel readout), ms |
//! | `latent_waypoints` | list<float64>        | yes   | the latent plan, same layout as `base_waypoints` |
//! | `latent_reasoning` | utf8                 | yes   | the verbalised latent reasoning; null where no verbalizer ran |
//! | `latent_parsed`   | bool                  | yes   | whether the latent readout was finite; false: the latent columns hold the fallback to the base plan; null where the latent tier never ran |
//!
//! The first eight columns are required; the optional ones may be absent from the file
//! altogether (they then read as `None`). Extra columns are ignored. Reading fails, naming
//! the file, column and row, on: a missing required column, a column of the wrong type, a
//! null in a non-null column, a NaN or infinite ADE / latency / embedding value, a negative
//! ADE, or embeddings of different lengths. [`write_scored`] applies the same checks before
//! writing anything, and writes atomically (temp file in the same directory + rename), so a
//! file that exists at `path` is always a complete, valid table.
//!
//! The file is written by the Parquet core the decision table uses (snappy, a
//! `gvla.schema_version` key in the file metadata); a table without the key predates it and
//! reads as version 1. The latent columns were added without a version bump on purpose:
//! they are optional and additive, so a table written now still reads in a build that
//! predates them (extra columns are ignored) and an older table reads here (they are `None`).

mod convert;
mod meta;
mod read;
mod source;
mod stream;
mod write;

pub use convert::DTYPE_KEY as BF16_DTYPE_KEY;
pub(crate) use convert::{as_f64, as_f64_lists, as_utf8};
pub use meta::{
    read_scored_meta, ScoredMeta, DATASET_FINGERPRINT_KEY, PART_KEY, POLICY_FINGERPRINT_KEY,
    SCORE_OPTIONS_KEY, SLOW_POLICY_FINGERPRINT_KEY,
};
pub use read::read_scored_shard;
pub use source::table_files as scored_table_files;
pub use stream::{for_each_scored_batch, read_scored, read_scored_columns, ScoredColumns};
pub use write::{write_scored, write_scored_chunks, write_scored_shard, write_scored_with_meta};

use crate::table::{Codec, MissingVersion, TableFormat};
use crate::DataError;
use gvla_core::Waypoint;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
    /// Whether the fast output parsed: `Some(false)` means the base plan is the
    /// constant-velocity fallback of a fast text that broke the contract (the embedding is
    /// still the policy's h_last); `None` in tables that predate the column.
    #[serde(default)]
    pub base_parsed: Option<bool>,
    /// ADE of the latent tier π_z, metres; `None` where it never ran (or an older table).
    #[serde(default)]
    pub latent_ade: Option<f64>,
    /// Wall time of a complete latent call, ms.
    #[serde(default)]
    pub latent_latency_ms: Option<f64>,
    #[serde(default)]
    pub latent_waypoints: Option<Vec<Waypoint>>,
    /// The verbalised latent reasoning, where a verbalizer ran.
    #[serde(default)]
    pub latent_reasoning: Option<String>,
    /// Whether the latent readout parsed (was finite): `Some(false)` means the latent
    /// columns hold the fallback to the base plan.
    #[serde(default)]
    pub latent_parsed: Option<bool>,
}

impl ScoredDecision {
    /// The row without its measured latencies (`base_latency_ms`, `slow_latency_ms`,
    /// `base_prefill_ms`, `latent_latency_ms` zeroed where set): what two runs of the same scoring share, e.g.
    /// the parts of a sharded run and the unsharded run.
    pub fn untimed(mut self) -> Self {
        self.base_latency_ms = 0.0;
        self.slow_latency_ms = self.slow_latency_ms.map(|_| 0.0);
        self.base_prefill_ms = self.base_prefill_ms.map(|_| 0.0);
        self.latent_latency_ms = self.latent_latency_ms.map(|_| 0.0);
        self
    }
}

/// Share of `rows` whose slow output parsed, over the rows where the slow policy ran
/// (`slow_parsed` is set); `None` where no row carries the flag (e.g. an older table).
pub fn slow_parse_rate(rows: &[ScoredDecision]) -> Option<f64> {
    parse_rate(rows.iter().map(|r| r.slow_parsed))
}

/// Share of `rows` whose fast output parsed, over the rows that carry `base_parsed`;
/// `None` where none does (an older table).
pub fn fast_parse_rate(rows: &[ScoredDecision]) -> Option<f64> {
    parse_rate(rows.iter().map(|r| r.base_parsed))
}

fn parse_rate(flags: impl Iterator<Item = Option<bool>>) -> Option<f64> {
    let (mut ran, mut parsed) = (0usize, 0usize);
    for p in flags.flatten() {
        ran += 1;
        parsed += usize::from(p);
    }
    (ran > 0).then_some(parsed as f64 / ran.max(1) as f64)
}

/// How a scored-decisions table breaks its contract (carried by [`DataError::Scored`]; I/O
/// and Parquet failures are the other [`DataError`] variants).
#[derive(Debug, thiserror::Error)]
pub enum ScoredError {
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

pub(crate) const REQUIRED: [&str; 8] = [
    "decision_id",
    "scene_id",
    "region",
    "base_ade",
    "slow_ade",
    "base_latency_ms",
    "slow_latency_ms",
    "embedding",
];

/// Version of the table's columns (the contract above).
pub const SCORED_SCHEMA_VERSION: u32 = 1;

/// Rows per record batch bound reader and writer memory at d = 2560 (~40 MB a batch);
/// row groups of 64 Ki rows (16 batches) keep the footer small and reads sequential; zstd.
/// Tables written before the version key existed read as version 1.
pub(crate) const FORMAT: TableFormat = TableFormat {
    version: SCORED_SCHEMA_VERSION,
    rows_per_batch: 4096,
    rows_per_group: 65_536,
    codec: Codec::Zstd,
    missing_version: MissingVersion::Assume(1),
};

/// Checks every row against the contract (module docs); `path` only names the file in errors.
pub fn validate_scored(path: &Path, rows: &[ScoredDecision]) -> Result<(), DataError> {
    RowCheck::new(true).check(path, 0, rows)
}

/// The row contract applied batch by batch: the embedding lengths seen so far carry over
/// from one batch to the next, so a file checked in batches fails where the whole file
/// checked at once fails, with the same message.
pub(crate) struct RowCheck {
    /// Whether the rows carry `embedding` (a pass that did not decode it skips its checks).
    embedding: bool,
    emb_len: Option<(usize, usize)>,
    scene_len: Option<(usize, usize)>,
}

impl RowCheck {
    pub(crate) fn new(embedding: bool) -> Self {
        Self {
            embedding,
            emb_len: None,
            scene_len: None,
        }
    }

    /// Checks `rows`, the file's rows from `row0` on.
    pub(crate) fn check(
        &mut self,
        path: &Path,
        row0: usize,
        rows: &[ScoredDecision],
    ) -> Result<(), DataError> {
        for (i, r) in rows.iter().enumerate() {
            let row = row0 + i;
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
            check_ade("latent_ade", r.latent_ade).map_err(|p| bad("latent_ade", p))?;
            check_ms(r.latent_latency_ms).map_err(|p| bad("latent_latency_ms", p))?;
            if self.embedding {
                check_embedding(path, row, r, "embedding", &r.embedding, &mut self.emb_len)?;
            }
            if let Some(s) = &r.scene_embedding {
                check_embedding(path, row, r, "scene_embedding", s, &mut self.scene_len)?;
            }
        }
        Ok(())
    }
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

#[cfg(test)]
mod parts_tests;
#[cfg(test)]
mod tests;
