//! A scoring run over a decision table: options, the manifest (latency calibration) and
//! resumable shards.

use crate::api::{DecodeOptions, Mode, Policy, PolicyError};
use crate::io::io_err;
use crate::score::latency::{calibrate, LatencyModel};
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

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Manifest {
    policy: String,
    slow_policy: Option<String>,
    mode: ScoreMode,
    decisions: usize,
    shard_size: usize,
    pub(crate) fast_latency: LatencyModel,
    pub(crate) slow_latency: Option<LatencyModel>,
}

/// Scores every decision; `horizons` are those of their dataset's `meta.json`. `slow`
/// defaults to `policy` (θ_b = θ_s). Where `shard_dir` is given, finished shards are kept
/// there and skipped on a rerun (resume).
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
        let path = shard_dir.map(|d| d.join(format!("shard-{si:05}.json")));
        let done = match path.as_ref().filter(|p| p.exists()) {
            Some(p) => {
                let done = read_shard(p)?;
                summary.resumed_shards += 1;
                task.advance(shard.len() as u64);
                done
            }
            None => {
                let done = score_shard(policy, slow_p, shard, horizons, opts, &manifest, &*task)?;
                if let Some(p) = &path {
                    write_json(p, &done)?;
                }
                done
            }
        };
        summary.unparseable += done.unparseable;
        rows.extend(done.rows);
    }
    drop(task);
    finish_summary(&rows, &mut summary);
    Ok((rows, summary))
}

/// The run's manifest: read back from `shard_dir` when a partial run left one (it must be
/// the same run), else measured now (latency calibration) and saved there.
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
    let fresh = || fresh_manifest(policy, slow, decisions.len(), opts, &cal_ctx);
    let Some(dir) = shard_dir else {
        return fresh();
    };
    let path = dir.join("manifest.json");
    if !path.exists() {
        let m = fresh()?;
        write_json(&path, &m)?;
        return Ok(m);
    }
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let m: Manifest = serde_json::from_slice(&bytes)
        .map_err(|e| PolicyError::Input(format!("{}: {e}", path.display())))?;
    if m.policy != policy.info().name
        || m.mode != opts.mode
        || m.decisions != decisions.len()
        || m.shard_size != opts.shard_size.max(1)
    {
        return Err(PolicyError::Input(format!(
            "{}: partial scoring from a different run (policy/mode/data); remove it",
            dir.display()
        )));
    }
    Ok(m)
}

/// A new manifest, with the latency calibration of each mode the run scores.
fn fresh_manifest(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: usize,
    opts: &ScoreOptions,
    cal_ctx: &[Context],
) -> Result<Manifest, PolicyError> {
    let calls = opts.calibration_calls;
    Ok(Manifest {
        policy: policy.info().name,
        slow_policy: slow.map(|s| s.info().name),
        mode: opts.mode,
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

fn read_shard(p: &Path) -> Result<ShardFile, PolicyError> {
    let bytes = std::fs::read(p).map_err(|e| io_err(p, e))?;
    serde_json::from_slice(&bytes).map_err(|e| PolicyError::Input(format!("{}: {e}", p.display())))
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
) -> Result<ShardFile, PolicyError> {
    let mut rows = Vec::with_capacity(shard.len());
    let mut unparseable = 0;
    for chunk in shard.chunks(opts.batch.max(1)) {
        let (r, u) = score_chunk(policy, slow, chunk, horizons, opts, manifest)?;
        rows.extend(r);
        unparseable += u;
        task.advance(chunk.len() as u64);
    }
    Ok(ShardFile { rows, unparseable })
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ShardFile {
    rows: Vec<ScoredDecision>,
    unparseable: usize,
}
