//! The batching benchmark (`gvla serve --bench-batch`): what one decision costs one thread
//! when decisions run one at a time ([`HybridPolicy::plan`], the unbatched server's path)
//! against a continuous batch holding up to k of them under a lane's admission rule
//! ([`crate::HybridBatch::room`] with a row budget), as a lane runs them,
//! every batch size on the same contexts in one run, the sizes' order rotated per
//! repetition. This is the ceiling of what batching can buy a server per core, before
//! request parsing, HTTP and the load generator (the same in both modes) dilute it; every
//! batched answer is checked against the unbatched one (same route, waypoints, reasoning,
//! fallback).

use crate::batch::BatchRequest;
use crate::output::{HybridOutput, RouteMode};
use crate::{HybridError, HybridPolicy};
use gvla_core::{median, Context};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// One batch size's figures (medians over the repetitions).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BatchSizeRow {
    /// Decisions in flight at most (1 = one at a time through `plan`).
    pub max_batch: usize,
    /// Wall time per decision on one thread, milliseconds.
    pub ms_per_decision: f64,
    /// 1000 / ms_per_decision.
    pub decisions_per_s: f64,
    /// The unbatched ms per decision over this size's (median of per-repetition ratios,
    /// each from the same repetition).
    pub speedup_over_unbatched: f64,
    /// Mean decode batch size over the run's steps.
    pub mean_decode_rows: f64,
    /// Answers (first repetition) equal to the unbatched ones.
    pub identical: usize,
}

/// The report of [`bench_batching`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BatchBenchReport {
    pub contexts: usize,
    pub reps: usize,
    pub mode: String,
    pub policy: String,
    /// The row budget of every batched run (`HybridBatch::room`).
    pub max_rows: usize,
    /// Decisions the unbatched run routed slow (first repetition).
    pub routed_slow: usize,
    pub sizes: Vec<BatchSizeRow>,
}

/// What decides "the same answer": route, waypoints, reasoning and fallback.
fn same(a: &HybridOutput, b: &HybridOutput) -> bool {
    a.route == b.route
        && a.waypoints == b.waypoints
        && a.reasoning == b.reasoning
        && a.fallback.as_ref().map(|f| (f.reason, &f.detail))
            == b.fallback.as_ref().map(|f| (f.reason, &f.detail))
}

fn no_batch() -> HybridError {
    HybridError::Batch(
        "this hybrid has no batch (a separate reasoner, a latent tier or a slow delay)".into(),
    )
}

/// Every context through `plan`, one at a time.
fn unbatched(
    hybrid: &HybridPolicy,
    contexts: &[Context],
    mode: RouteMode,
) -> Result<Vec<HybridOutput>, HybridError> {
    contexts
        .iter()
        .map(|c| hybrid.plan(c, mode, None))
        .collect()
}

/// Every context through one continuous batch of at most `k` decisions (admitted as room
/// frees under `max_rows`, as a lane does); the answers in context order and the mean
/// decode rows per step.
fn batched(
    hybrid: &HybridPolicy,
    contexts: &[Context],
    mode: RouteMode,
    k: usize,
    max_rows: usize,
) -> Result<(Vec<HybridOutput>, f64), HybridError> {
    let mut batch = hybrid.batch().ok_or_else(no_batch)?;
    let mut out: Vec<Option<HybridOutput>> = vec![None; contexts.len()];
    let (mut next, mut steps, mut rows) = (0usize, 0usize, 0usize);
    let collect = |answers: crate::Answers, out: &mut Vec<Option<HybridOutput>>| {
        for (key, a) in answers {
            let slot = usize::try_from(key).ok().and_then(|i| out.get_mut(i));
            if let Some(s) = slot {
                *s = Some(a?);
            }
        }
        Ok::<(), HybridError>(())
    };
    while next < contexts.len() || batch.pending() > 0 {
        let room = batch.room(k, max_rows).min(contexts.len() - next);
        if room > 0 {
            let reqs: Vec<BatchRequest<'_>> = (next..next + room)
                .map(|i| BatchRequest {
                    key: i as u64,
                    ctx: &contexts[i],
                    mode,
                    deadline: None,
                })
                .collect();
            next += room;
            collect(batch.admit(&reqs), &mut out)?;
        }
        if batch.running() > 0 {
            steps += 1;
            rows += batch.running();
            collect(batch.step()?, &mut out)?;
        }
    }
    let answers = out.into_iter().collect::<Option<Vec<_>>>();
    let answers = answers.ok_or_else(|| HybridError::Batch("a decision left no answer".into()))?;
    Ok((answers, rows as f64 / steps.max(1) as f64))
}

/// Runs `contexts` unbatched and at each of `sizes` (1 and repeats ignored), `reps` times, the order
/// of the sizes rotated per repetition; the caller picks the thread (one, for a per-core
/// figure). Errors where the hybrid cannot batch.
pub fn bench_batching(
    hybrid: &HybridPolicy,
    contexts: &[Context],
    mode: RouteMode,
    sizes: &[usize],
    max_rows: usize,
    reps: usize,
) -> Result<BatchBenchReport, HybridError> {
    if hybrid.batch().is_none() {
        return Err(no_batch());
    }
    let mut all: Vec<usize> = vec![1];
    for &k in sizes {
        if k >= 2 && !all.contains(&k) {
            all.push(k);
        }
    }
    let n = contexts.len().max(1) as f64;
    let mut ms = vec![Vec::new(); all.len()];
    let mut speed = vec![Vec::new(); all.len()];
    let mut rows = vec![1.0; all.len()];
    let mut identical = vec![0usize; all.len()];
    // The answers every run is checked against; also the warm-up of the timed runs.
    let reference = unbatched(hybrid, contexts, mode)?;
    for rep in 0..reps.max(1) {
        let mut this = vec![0.0; all.len()];
        for j in 0..all.len() {
            let i = (j + rep) % all.len();
            let t = Instant::now();
            let answers = if all[i] == 1 {
                unbatched(hybrid, contexts, mode)?
            } else {
                let (a, r) = batched(hybrid, contexts, mode, all[i], max_rows)?;
                rows[i] = r;
                a
            };
            this[i] = t.elapsed().as_secs_f64() * 1e3 / n;
            if rep == 0 {
                identical[i] = answers
                    .iter()
                    .zip(&reference)
                    .filter(|(a, b)| same(a, b))
                    .count();
            }
        }
        for i in 0..all.len() {
            ms[i].push(this[i]);
            speed[i].push(this[0] / this[i]);
        }
    }
    let m = |v: &[f64]| median(v).unwrap_or(f64::NAN);
    let sizes = (0..all.len())
        .map(|i| BatchSizeRow {
            max_batch: all[i],
            ms_per_decision: m(&ms[i]),
            decisions_per_s: 1e3 / m(&ms[i]),
            speedup_over_unbatched: m(&speed[i]),
            mean_decode_rows: rows[i],
            identical: identical[i],
        })
        .collect();
    Ok(BatchBenchReport {
        contexts: contexts.len(),
        reps: reps.max(1),
        mode: mode.as_str().into(),
        policy: hybrid.base().info().name,
        max_rows,
        routed_slow: reference
            .iter()
            .filter(|o| o.route == gvla_policy::Mode::Slow)
            .count(),
        sizes,
    })
}
