//! A scoring run over a decision table: options, the manifest (latency calibration) and
//! resumable shards.

use crate::api::{DecodeOptions, Mode, Policy, PolicyError};
use crate::io::{data_err, io_err};
use crate::score::latency::{calibrate, LatencyModel};
use crate::score::provenance::{check, provenance, Provenance};
use crate::score::rows::{contexts, score_chunk};
use crate::score::summary::{finish_summary, ScoreSummary};
use crate::train::checkpoint::write_json;
use gvla_core::{Context, Horizons, Progress, ProgressTask};
use gvla_data::{Decision, ScoredDecision};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which columns to fill.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoreMode {
    /// Base columns only.
    Fast,
    /// Slow columns only (base columns zero): merge into a fast table with [`merge_slow`].
    Slow,
    /// Base and slow columns.
    Both,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreOptions {
    pub mode: ScoreMode,
    pub batch: usize,
    pub decode: DecodeOptions,
    /// Single calls per mode measured for the latency calibration.
    pub calibration_calls: usize,
    /// Decisions per resumable shard.
    pub shard_size: usize,
}

impl Default for ScoreOptions {
    fn default() -> Self {
        Self {
            mode: ScoreMode::Fast,
            batch: 32,
            decode: DecodeOptions::default(),
            calibration_calls: 12,
            shard_size: 1024,
        }
    }
}

/// Version of the shard directory's layout; 2: Parquet shards and a provenance.
const SHARDS_FORMAT: u32 = 2;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Manifest {
    format: u32,
    /// What the rows depend on; `None` where the run keeps no shards.
    provenance: Option<Provenance>,
    decisions: usize,
    shard_size: usize,
    pub(crate) fast_latency: LatencyModel,
    pub(crate) slow_latency: Option<LatencyModel>,
}

/// Scores every decision; `horizons` are those of their dataset's `meta.json`. `slow`
/// defaults to `policy` (θ_b = θ_s). Where `shard_dir` is given, finished shards are kept
/// there (binary Parquet, so a resumed run equals an uninterrupted one bit for bit) and
/// skipped on a rerun of the same inputs; a rerun with other decisions, weights or options
/// is refused (see `score/provenance.rs`).
pub fn score_decisions(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
    shard_dir: Option<&Path>,
    progress: &dyn Progress,
) -> Result<(Vec<ScoredDecision>, ScoreSummary), PolicyError> {
    if decisions.is_empty() {
        return Err(PolicyError::Input("no decisions to score".into()));
    }
    let slow_p = slow.unwrap_or(policy);
    let manifest = open_manifest(policy, slow, decisions, horizons, opts, shard_dir)?;
    let task = progress.task("scoring", decisions.len() as u64);
    let mut summary = ScoreSummary {
        fast_latency: manifest.fast_latency,
        slow_latency: manifest.slow_latency,
        ..ScoreSummary::default()
    };
    let mut rows = Vec::with_capacity(decisions.len());
    for (si, shard) in decisions.chunks(manifest.shard_size).enumerate() {
        let path = shard_dir.map(|d| d.join(format!("shard-{si:05}.parquet")));
        let done = match path.as_ref().filter(|p| p.exists()) {
            Some(p) => {
                let done = read_shard(p, shard)?;
                summary.resumed_shards += 1;
                task.advance(shard.len() as u64);
                done
            }
            None => {
                let done = score_shard(policy, slow_p, shard, horizons, opts, &manifest, &*task)?;
                if let Some(p) = &path {
                    gvla_data::write_scored_shard(p, &done).map_err(|e| data_err(p, e))?;
                }
                done
            }
        };
        // The shard's own flags, so a resumed shard counts exactly as a scored one.
        summary.unparseable += done.iter().filter(|r| r.slow_parsed == Some(false)).count();
        rows.extend(done);
    }
    drop(task);
    finish_summary(&rows, &mut summary);
    Ok((rows, summary))
}

/// The run's manifest: read back from `shard_dir` when a partial run left one (its
/// provenance must match this run's), else measured now (latency calibration) and saved.
fn open_manifest(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
    shard_dir: Option<&Path>,
) -> Result<Manifest, PolicyError> {
    let cal_ctx = contexts(
        &decisions[..decisions.len().min(opts.calibration_calls + 1)],
        horizons,
    )?;
    let Some(dir) = shard_dir else {
        return fresh_manifest(policy, slow, decisions.len(), opts, &cal_ctx, None);
    };
    let probe = cal_ctx
        .first()
        .ok_or_else(|| PolicyError::Input("no decisions to score".into()))?;
    let now = provenance(policy, slow, decisions, horizons, opts, probe)?;
    // Temp files of a run killed mid-write are never read; remove them.
    gvla_data::remove_stale_temps(dir).map_err(|e| data_err(dir, e))?;
    let path = dir.join("manifest.json");
    if !path.exists() {
        let m = fresh_manifest(policy, slow, decisions.len(), opts, &cal_ctx, Some(now))?;
        write_json(&path, &m)?;
        return Ok(m);
    }
    let start_over = format!(
        "delete {} (or pass `--fresh` to `gvla score`) to start over",
        dir.display()
    );
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let m: Manifest = serde_json::from_slice(&bytes).map_err(|e| {
        PolicyError::Input(format!(
            "{}: not a manifest of this gvla's scoring shards ({e}); {start_over}",
            path.display()
        ))
    })?;
    let stored = match (&m.provenance, m.format) {
        (Some(p), SHARDS_FORMAT) => p,
        _ => {
            return Err(PolicyError::Input(format!(
                "{}: shards of format {} (this gvla writes {SHARDS_FORMAT}); {start_over}",
                path.display(),
                m.format
            )))
        }
    };
    check(dir, stored, &now)?;
    Ok(m)
}

/// A new manifest, with the latency calibration of each mode the run scores.
fn fresh_manifest(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: usize,
    opts: &ScoreOptions,
    cal_ctx: &[Context],
    provenance: Option<Provenance>,
) -> Result<Manifest, PolicyError> {
    let calls = opts.calibration_calls;
    Ok(Manifest {
        format: SHARDS_FORMAT,
        provenance,
        decisions,
        shard_size: opts.shard_size.max(1),
        fast_latency: match opts.mode {
            ScoreMode::Slow => LatencyModel::default(),
            _ => calibrate(policy, cal_ctx, Mode::Fast, &opts.decode, calls)?,
        },
        slow_latency: match opts.mode {
            ScoreMode::Fast => None,
            _ => Some(calibrate(
                slow.unwrap_or(policy),
                cal_ctx,
                Mode::Slow,
                &opts.decode,
                calls,
            )?),
        },
    })
}

/// A finished shard, checked to hold exactly the rows of `shard` (the manifest's
/// provenance already matched; this catches a shard file from elsewhere).
fn read_shard(p: &Path, shard: &[Decision]) -> Result<Vec<ScoredDecision>, PolicyError> {
    let rows = gvla_data::read_scored_shard(p).map_err(|e| data_err(p, e))?;
    let same =
        rows.len() == shard.len() && rows.iter().zip(shard).all(|(r, d)| r.decision_id == d.id);
    if !same {
        return Err(PolicyError::Input(format!(
            "{}: holds other decisions than this shard of the run; delete its folder to \
             start over",
            p.display()
        )));
    }
    Ok(rows)
}

/// Scores one shard batch by batch, advancing `task` per batch.
fn score_shard(
    policy: &dyn Policy,
    slow: &dyn Policy,
    shard: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
    manifest: &Manifest,
    task: &dyn ProgressTask,
) -> Result<Vec<ScoredDecision>, PolicyError> {
    let mut rows = Vec::with_capacity(shard.len());
    for chunk in shard.chunks(opts.batch.max(1)) {
        let (r, _) = score_chunk(policy, slow, chunk, horizons, opts, manifest)?;
        rows.extend(r);
        task.advance(chunk.len() as u64);
    }
    Ok(rows)
}
