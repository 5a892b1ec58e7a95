//! One batch of decisions scored into table rows: base columns from the fast plan, slow
//! columns from the slow plan, and the hybrid's fallback where the slow output does not parse;
//! a fast output that does not parse takes `fast_fallback`'s constant-velocity plan.

use crate::api::{BatchPlan, Mode, Policy, PolicyError, StageTimings};
use crate::baselines::fast_fallback;
use crate::score::run::{Manifest, ScoreMode, ScoreOptions};
use crate::train::examples::decision_context;
use gvla_core::{Context, Horizons};
use gvla_data::{Decision, ScoredDecision};

pub(crate) fn contexts(chunk: &[Decision], h: &Horizons) -> Result<Vec<Context>, PolicyError> {
    chunk.iter().map(|d| decision_context(d, h)).collect()
}

/// A fast result whose text did not parse, as the fast-fallback rule's plan: the embedding
/// from a fresh prefill of `ctx` (the error carries none; one extra prefill, on this path
/// only, not charged), the constant-velocity waypoints, and the attempt's cost — measured
/// (`wall_ms`, batch 1) or, in a batch, the latency model's prefill plus H tokens.
fn fallback_plan(
    base: &dyn Policy,
    ctx: &Context,
    h: &Horizons,
    wall_ms: Option<f64>,
) -> Result<BatchPlan, PolicyError> {
    let p = base.prefill(ctx)?;
    let prefill_ms = p.prefill_ms();
    let timings = wall_ms.map_or_else(StageTimings::default, |w| StageTimings {
        prefill_ms,
        decode_ms: (w - prefill_ms).max(0.0),
        total_ms: w,
    });
    let mut plan = fast_fallback(ctx, h.future_steps, p.embedding().to_vec(), timings);
    if wall_ms.is_none() {
        plan.tokens.action = h.future_steps;
    }
    Ok(BatchPlan {
        plan,
        scene_embedding: None,
    })
}

fn base_row(
    d: &Decision,
    f: &BatchPlan,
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

/// A row's base columns from its fast plan (`parsed`: false for the fast-fallback plan), or
/// only the decision's identity where the fast policy did not run (slow-only scoring).
fn fast_row(
    d: &Decision,
    f: Option<&(BatchPlan, bool)>,
    single: bool,
    m: &Manifest,
) -> Result<ScoredDecision, PolicyError> {
    Ok(match f {
        Some((f, parsed)) => ScoredDecision {
            base_parsed: Some(*parsed),
            ..base_row(d, f, single, m)?
        },
        None => ScoredDecision {
            decision_id: d.id.clone(),
            scene_id: d.scene_id.clone(),
            region: d.region.clone(),
            event: Some(d.facts.event.as_str().to_string()),
            ..ScoredDecision::default()
        },
    })
}

/// Scores one chunk of decisions (of a dataset with horizons `h`).
pub(crate) fn score_chunk(
    base: &dyn Policy,
    slow: &dyn Policy,
    chunk: &[Decision],
    h: &Horizons,
    opts: &ScoreOptions,
    m: &Manifest,
) -> Result<(Vec<ScoredDecision>, usize), PolicyError> {
    let ctxs = contexts(chunk, h)?;
    let single = opts.batch <= 1;
    let fast_started = std::time::Instant::now();
    let fast = match opts.mode {
        ScoreMode::Slow => None,
        _ => Some(base.plan_batch(&ctxs, Mode::Fast, &opts.decode)?),
    };
    let fast_wall_ms = single.then(|| fast_started.elapsed().as_secs_f64() * 1e3);
    // Batch 1: the slow call's wall time is the attempt's measured latency, also where
    // its output does not parse (the error carries no timings).
    let slow_started = std::time::Instant::now();
    let slow_rows = match opts.mode {
        ScoreMode::Fast => None,
        _ => Some(slow.plan_batch(&ctxs, Mode::Slow, &opts.decode)?),
    };
    let slow_wall_ms = slow_started.elapsed().as_secs_f64() * 1e3;
    let mut unparseable = 0;
    let mut out = Vec::with_capacity(chunk.len());
    let mut fast_iter = fast.map(|v| v.into_iter());
    for (i, d) in chunk.iter().enumerate() {
        let f = match fast_iter.as_mut().and_then(|it| it.next()) {
            Some(Ok(f)) => Some((f, true)),
            Some(Err(PolicyError::Unparseable { .. })) => {
                Some((fallback_plan(base, &ctxs[i], h, fast_wall_ms)?, false))
            }
            Some(Err(e)) => return Err(e),
            None => None,
        };
        let mut row = fast_row(d, f.as_ref(), single, m)?;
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
                // gvla_core::slow_or_fallback's rule: a slow output that does not parse
                // falls back to the fast plan, after paying for the attempt.
                Err(PolicyError::Unparseable { text, .. }) => {
                    unparseable += 1;
                    // Without base columns (slow-only run) `merge_slow` applies the fallback.
                    row.slow_ade = f.as_ref().map(|_| base_ade);
                    let attempt = if single {
                        slow_wall_ms
                    } else {
                        lat.prefill_ms + lat.per_token_ms * opts.decode.max_reasoning_tokens as f64
                    };
                    row.slow_latency_ms =
                        Some(attempt + if f.is_some() { base_latency } else { 0.0 });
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
