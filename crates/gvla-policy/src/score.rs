//! Scoring (GovernorVLA eq. 9): run a policy over decisions and fill the scored-decisions
//! table — ADE, waypoints, embeddings, reasoning and latencies — batched, with progress
//! and resumable shards.
//!
//! Latency: a batch has no per-decision wall time, so each row's latency comes from a
//! calibration of *single* calls measured in the same run (median prefill, median decode
//! time per generated token) applied to the row's own token counts. With `batch = 1`
//! every row carries its own measured wall times instead.

use crate::api::{DecodeOptions, Mode, PlanOutput, Policy, PolicyError};
use crate::examples::decision_context;
use crate::io::io_err;
use crate::train::write_json;
use gvla_core::{Context, Horizons};
use gvla_data::{Decision, ScoredDecision};
use indicatif::{ProgressBar, ProgressStyle};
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
#[serde(default)]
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

/// Single-call latency model of one mode: `prefill_ms + per_token_ms · generated tokens`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyModel {
    pub prefill_ms: f64,
    pub per_token_ms: f64,
    pub calls: usize,
}

impl LatencyModel {
    fn total(&self, p: &PlanOutput) -> f64 {
        self.prefill_ms + self.per_token_ms * (p.tokens.reasoning + p.tokens.action) as f64
    }
}

/// Measures single calls (after one warm-up) on the first contexts.
pub fn calibrate(
    policy: &dyn Policy,
    ctxs: &[Context],
    mode: Mode,
    opts: &DecodeOptions,
    calls: usize,
) -> Result<LatencyModel, PolicyError> {
    let mut pre = Vec::new();
    let mut per = Vec::new();
    for (i, c) in ctxs.iter().take(calls + 1).enumerate() {
        let p = match policy.plan(c, mode, opts) {
            Ok(p) => p,
            Err(PolicyError::Unparseable { .. }) => continue,
            Err(e) => return Err(e),
        };
        if i == 0 {
            continue;
        }
        pre.push(p.timings.prefill_ms);
        let n = (p.tokens.reasoning + p.tokens.action).max(1);
        per.push(p.timings.decode_ms / n as f64);
    }
    Ok(LatencyModel {
        prefill_ms: gvla_core::median(&pre).unwrap_or(0.0),
        per_token_ms: gvla_core::median(&per).unwrap_or(0.0),
        calls: pre.len(),
    })
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Manifest {
    policy: String,
    slow_policy: Option<String>,
    mode: ScoreMode,
    decisions: usize,
    shard_size: usize,
    fast_latency: LatencyModel,
    slow_latency: Option<LatencyModel>,
}

fn contexts(chunk: &[Decision], h: &Horizons) -> Result<Vec<Context>, PolicyError> {
    chunk.iter().map(|d| decision_context(d, h)).collect()
}

fn horizons_of(d: &[Decision]) -> Horizons {
    Horizons {
        future_steps: d.first().map_or(24, |d| d.future.len()),
        ..Horizons::default()
    }
}

fn base_row(
    d: &Decision,
    f: &crate::api::BatchPlan,
    single: bool,
    m: &Manifest,
) -> Result<ScoredDecision, PolicyError> {
    let base_ade = gvla_core::ade(&f.plan.waypoints, &d.future).ok_or_else(|| {
        PolicyError::Input(format!("decision {}: plan and future lengths differ", d.id))
    })?;
    let (base_latency, base_prefill) = if single {
        (f.plan.timings.total_ms, f.plan.timings.prefill_ms)
    } else {
        (m.fast_latency.total(&f.plan), m.fast_latency.prefill_ms)
    };
    Ok(ScoredDecision {
        decision_id: d.id.clone(),
        scene_id: d.scene_id.clone(),
        region: d.region.clone(),
        base_ade,
        base_latency_ms: base_latency,
        base_prefill_ms: Some(base_prefill),
        embedding: f.plan.embedding.clone(),
        scene_embedding: f.scene_embedding.clone(),
        base_waypoints: Some(f.plan.waypoints.clone()),
        event: Some(d.facts.event.as_str().to_string()),
        ..ScoredDecision::default()
    })
}

/// Scores one chunk of decisions.
fn score_chunk(
    base: &dyn Policy,
    slow: &dyn Policy,
    chunk: &[Decision],
    opts: &ScoreOptions,
    m: &Manifest,
) -> Result<(Vec<ScoredDecision>, usize), PolicyError> {
    let ctxs = contexts(chunk, &horizons_of(chunk))?;
    let single = opts.batch <= 1;
    let fast = match opts.mode {
        ScoreMode::Slow => None,
        _ => Some(base.plan_batch(&ctxs, Mode::Fast, &opts.decode)?),
    };
    let slow_rows = match opts.mode {
        ScoreMode::Fast => None,
        _ => Some(slow.plan_batch(&ctxs, Mode::Slow, &opts.decode)?),
    };
    let mut unparseable = 0;
    let mut out = Vec::with_capacity(chunk.len());
    let mut fast_iter = fast.map(|v| v.into_iter());
    for (i, d) in chunk.iter().enumerate() {
        let f = match fast_iter.as_mut().and_then(|it| it.next()) {
            Some(f) => Some(f?),
            None => None,
        };
        let mut row = match &f {
            Some(f) => base_row(d, f, single, m)?,
            None => ScoredDecision {
                decision_id: d.id.clone(),
                scene_id: d.scene_id.clone(),
                region: d.region.clone(),
                event: Some(d.facts.event.as_str().to_string()),
                ..ScoredDecision::default()
            },
        };
        let base_ade = row.base_ade;
        let base_latency = row.base_latency_ms;
        if let Some(rows) = &slow_rows {
            let lat = m.slow_latency.unwrap_or_default();
            match &rows[i] {
                Ok(s) => {
                    row.slow_ade = gvla_core::ade(&s.plan.waypoints, &d.future);
                    row.slow_latency_ms = Some(if single {
                        s.plan.timings.total_ms
                    } else {
                        lat.total(&s.plan)
                    });
                    row.slow_waypoints = Some(s.plan.waypoints.clone());
                    row.reasoning = s.plan.reasoning.clone();
                    row.slow_parsed = Some(true);
                }
                // The hybrid's rule: a slow output that does not parse falls back to the
                // fast plan, after paying for the attempt.
                Err(PolicyError::Unparseable { text, .. }) => {
                    unparseable += 1;
                    // Without base columns (slow-only run) `merge_slow` applies the fallback.
                    row.slow_ade = f.as_ref().map(|_| base_ade);
                    row.slow_latency_ms = Some(
                        lat.prefill_ms
                            + lat.per_token_ms * opts.decode.max_reasoning_tokens as f64
                            + if f.is_some() { base_latency } else { 0.0 },
                    );
                    row.slow_waypoints = row.base_waypoints.clone();
                    row.reasoning = Some(text.clone());
                    row.slow_parsed = Some(false);
                }
                Err(e) => return Err(PolicyError::Model(format!("decision {}: {e}", d.id))),
            }
        }
        out.push(row);
    }
    Ok((out, unparseable))
}

/// Scores every decision. `slow` defaults to `policy` (θ_b = θ_s). Where `shard_dir` is
/// given, finished shards are kept there and skipped on a rerun (resume).
pub fn score_decisions(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: &[Decision],
    opts: &ScoreOptions,
    shard_dir: Option<&Path>,
    progress: bool,
) -> Result<(Vec<ScoredDecision>, ScoreSummary), PolicyError> {
    if decisions.is_empty() {
        return Err(PolicyError::Input("no decisions to score".into()));
    }
    let slow_p = slow.unwrap_or(policy);
    let cal_ctx = contexts(
        &decisions[..decisions.len().min(opts.calibration_calls + 1)],
        &horizons_of(decisions),
    )?;
    let fresh = || -> Result<Manifest, PolicyError> {
        Ok(Manifest {
            policy: policy.info().name,
            slow_policy: slow.map(|s| s.info().name),
            mode: opts.mode,
            decisions: decisions.len(),
            shard_size: opts.shard_size.max(1),
            fast_latency: match opts.mode {
                ScoreMode::Slow => LatencyModel::default(),
                _ => calibrate(
                    policy,
                    &cal_ctx,
                    Mode::Fast,
                    &opts.decode,
                    opts.calibration_calls,
                )?,
            },
            slow_latency: match opts.mode {
                ScoreMode::Fast => None,
                _ => Some(calibrate(
                    slow_p,
                    &cal_ctx,
                    Mode::Slow,
                    &opts.decode,
                    opts.calibration_calls,
                )?),
            },
        })
    };
    let manifest = match shard_dir {
        Some(dir) => {
            let path = dir.join("manifest.json");
            if path.exists() {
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
                m
            } else {
                let m = fresh()?;
                write_json(&path, &m)?;
                m
            }
        }
        None => fresh()?,
    };
    let pb = if progress {
        ProgressBar::new(decisions.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(s) = ProgressStyle::with_template(
        "scoring [{elapsed_precise}] {bar:30} {pos}/{len} decisions ({per_sec}, eta {eta})",
    ) {
        pb.set_style(s);
    }
    let mut rows = Vec::with_capacity(decisions.len());
    let mut summary = ScoreSummary {
        fast_latency: manifest.fast_latency,
        slow_latency: manifest.slow_latency,
        ..ScoreSummary::default()
    };
    for (si, shard) in decisions.chunks(manifest.shard_size).enumerate() {
        let path = shard_dir.map(|d| d.join(format!("shard-{si:05}.json")));
        if let Some(p) = path.as_ref().filter(|p| p.exists()) {
            let bytes = std::fs::read(p).map_err(|e| io_err(p, e))?;
            let done: ShardFile = serde_json::from_slice(&bytes)
                .map_err(|e| PolicyError::Input(format!("{}: {e}", p.display())))?;
            summary.unparseable += done.unparseable;
            summary.resumed_shards += 1;
            rows.extend(done.rows);
            pb.inc(shard.len() as u64);
            continue;
        }
        let mut shard_rows = Vec::with_capacity(shard.len());
        let mut bad = 0;
        for chunk in shard.chunks(opts.batch.max(1)) {
            let (r, u) = score_chunk(policy, slow_p, chunk, opts, &manifest)?;
            shard_rows.extend(r);
            bad += u;
            pb.inc(chunk.len() as u64);
        }
        if let Some(p) = &path {
            write_json(
                p,
                &ShardFile {
                    rows: shard_rows.clone(),
                    unparseable: bad,
                },
            )?;
        }
        summary.unparseable += bad;
        rows.extend(shard_rows);
    }
    pb.finish_and_clear();
    summary.rows = rows.len();
    summary.base_ade_mean =
        gvla_core::mean(&rows.iter().map(|r| r.base_ade).collect::<Vec<_>>()).unwrap_or(f64::NAN);
    let slow: Vec<f64> = rows.iter().filter_map(|r| r.slow_ade).collect();
    summary.slow_ade_mean = gvla_core::mean(&slow);
    summary.slow_parse_rate = gvla_data::slow_parse_rate(&rows);
    long_tail_summary(&rows, &mut summary);
    Ok((rows, summary))
}

/// Base vs slow ADE on this table's own long tail (base ADE ≥ its 90th percentile).
fn long_tail_summary(rows: &[ScoredDecision], s: &mut ScoreSummary) {
    let base: Vec<f64> = rows.iter().map(|r| r.base_ade).collect();
    let Some(thr) = gvla_core::percentile(&base, 90.0) else {
        return;
    };
    let tail: Vec<&ScoredDecision> = rows.iter().filter(|r| r.base_ade >= thr).collect();
    s.long_tail_threshold = Some(thr);
    s.long_tail_n = tail.len();
    s.long_tail_base_ade = gvla_core::mean(&tail.iter().map(|r| r.base_ade).collect::<Vec<_>>());
    let slow: Vec<f64> = tail.iter().filter_map(|r| r.slow_ade).collect();
    if slow.len() == tail.len() {
        s.long_tail_slow_ade = gvla_core::mean(&slow);
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ShardFile {
    rows: Vec<ScoredDecision>,
    unparseable: usize,
}

/// Counts and latency calibration of a scoring run (saved beside the table).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ScoreSummary {
    pub rows: usize,
    pub unparseable: usize,
    pub resumed_shards: usize,
    pub base_ade_mean: f64,
    pub slow_ade_mean: Option<f64>,
    pub fast_latency: LatencyModel,
    pub slow_latency: Option<LatencyModel>,
    /// Share of the rows where the slow policy ran whose output parsed (the rest fall back
    /// to the base plan); `None` in fast-only runs.
    pub slow_parse_rate: Option<f64>,
    /// The table's own long tail: base ADE ≥ its 90th percentile (the oracle's subset).
    pub long_tail_threshold: Option<f64>,
    pub long_tail_n: usize,
    pub long_tail_base_ade: Option<f64>,
    pub long_tail_slow_ade: Option<f64>,
}

/// Fills the slow columns of `rows` (matched by decision id) from `slow_rows`.
pub fn merge_slow(
    rows: &mut [ScoredDecision],
    slow_rows: &[ScoredDecision],
) -> Result<(), PolicyError> {
    let by_id: std::collections::HashMap<&str, &ScoredDecision> = slow_rows
        .iter()
        .map(|r| (r.decision_id.as_str(), r))
        .collect();
    for r in rows.iter_mut() {
        let s = by_id.get(r.decision_id.as_str()).ok_or_else(|| {
            PolicyError::Input(format!(
                "decision {} missing from the slow table",
                r.decision_id
            ))
        })?;
        r.reasoning = s.reasoning.clone();
        // False where the slow columns below are the fallback to the fast plan.
        r.slow_parsed = Some(s.slow_ade.is_some() && s.slow_parsed != Some(false));
        match s.slow_ade {
            Some(a) => {
                r.slow_ade = Some(a);
                r.slow_latency_ms = s.slow_latency_ms;
                r.slow_waypoints = s.slow_waypoints.clone();
            }
            // An unparseable slow output: the fast plan, after paying for the attempt.
            None => {
                r.slow_ade = Some(r.base_ade);
                r.slow_latency_ms = s.slow_latency_ms.map(|l| l + r.base_latency_ms);
                r.slow_waypoints = r.base_waypoints.clone();
            }
        }
    }
    Ok(())
}

/// Writes the summary JSON atomically.
pub fn write_summary(path: &Path, s: &ScoreSummary) -> Result<(), PolicyError> {
    write_json(path, s)
}
