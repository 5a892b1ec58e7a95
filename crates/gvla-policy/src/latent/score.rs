//! The scored table's latent columns (`latent_ade`, `latent_latency_ms`,
//! `latent_waypoints`, `latent_reasoning`, `latent_parsed`): the student run over
//! decisions, batched, its rows merged by decision id into an existing table.
//!
//! Latency: a latent decision has a fixed amount of work (prefill, M latent steps, one
//! readout; no data-dependent length), so in a batched run each row's latency is the
//! median of single calls measured at the start of the same run (`score::latency`);
//! with `batch = 1` every row carries its own measured wall time.

use crate::api::{Mode, PolicyError};
use crate::latent::policy::LatentVla;
use crate::score::latency::{calibrate, LatencyModel};
use crate::score::rows::contexts;
use crate::score::run::ScoreOptions;
use gvla_core::{Horizons, LongTail, Progress};
use gvla_data::{Decision, ScoredDecision};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// What a latent scoring run measured.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LatentScoreSummary {
    pub rows: usize,
    /// Rows whose reasoning was verbalised (all of them unless the run capped it, e.g. the
    /// demo: the verbalizer is off the action path and costs more than the decision).
    #[serde(default)]
    pub verbalized: usize,
    /// Rows whose readout was not finite (their latent columns hold the base plan).
    pub unparseable: usize,
    /// Rows whose verbalised reasoning did not end within the cap (`latent_reasoning`
    /// then holds the text so far); 0 where the student has no verbalizer.
    pub verbalizer_unparsed: usize,
    pub latent_latency: LatencyModel,
    pub latent_ade_mean: Option<f64>,
    pub base_ade_mean: Option<f64>,
    /// The training region's long tail ([`LatentScoreSummary::set_long_tail`]; `None` / 0
    /// where the run was not given ε_90): mean base and latent ADE.
    pub long_tail_threshold: Option<f64>,
    pub long_tail_n: usize,
    pub long_tail_base_ade: Option<f64>,
    pub long_tail_latent_ade: Option<f64>,
}

/// Fills the latent columns of the rows of `rows` whose decisions are in `decisions`
/// (every decision must have a row: the base columns come from an earlier run).
/// `explain_max`: verbalise the reasoning of at most this many decisions, the first ones
/// in `decisions` order (`None`: all); the others keep `latent_reasoning` empty.
pub fn score_latent(
    student: &LatentVla,
    rows: &mut [ScoredDecision],
    decisions: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
    explain_max: Option<usize>,
    progress: &dyn Progress,
) -> Result<LatentScoreSummary, PolicyError> {
    let Some(first) = decisions.first() else {
        return Err(PolicyError::Input("no decisions to score".into()));
    };
    let at: HashMap<String, usize> = rows
        .iter()
        .enumerate()
        .map(|(i, r)| (r.decision_id.clone(), i))
        .collect();
    if let Some(d) = decisions.iter().find(|d| !at.contains_key(&d.id)) {
        return Err(PolicyError::Input(format!(
            "decision {} has no row in the table to merge into (first: {})",
            d.id, first.id
        )));
    }
    let n_cal = decisions.len().min(opts.calibration_calls + 1);
    let cal = contexts(&decisions[..n_cal], horizons)?;
    let lat = calibrate(
        student,
        &cal,
        Mode::Slow,
        &opts.decode,
        opts.calibration_calls,
    )?;
    let single = opts.batch <= 1;
    let task = progress.task("latent scoring", decisions.len() as u64);
    let mut summary = LatentScoreSummary {
        latent_latency: lat,
        ..LatentScoreSummary::default()
    };
    for chunk in decisions.chunks(opts.batch.max(1)) {
        let ctxs = contexts(chunk, horizons)?;
        let plans = student.plan_latent_many(&ctxs, &opts.decode, opts.batch.max(1))?;
        let todo = explain_max.map_or(ctxs.len(), |m| m.saturating_sub(summary.verbalized));
        let mut texts = verbalise(student, &ctxs[..todo.min(ctxs.len())], &mut summary)?;
        texts.resize(ctxs.len(), None);
        for ((d, p), text) in chunk.iter().zip(plans).zip(texts) {
            let r = &mut rows[at[&d.id]];
            r.latent_reasoning = text;
            match p {
                Ok(b) => {
                    r.latent_ade = gvla_core::ade(&b.plan.waypoints, &d.future);
                    r.latent_latency_ms = Some(if single {
                        b.plan.timings.total_ms
                    } else {
                        lat.total(&b.plan)
                    });
                    r.latent_waypoints = Some(b.plan.waypoints);
                    r.latent_parsed = Some(true);
                }
                // The hybrid's rule: the base plan, after paying for the attempt.
                Err(PolicyError::Unparseable { .. }) => {
                    summary.unparseable += 1;
                    r.latent_ade = Some(r.base_ade);
                    r.latent_latency_ms = Some(lat.prefill_ms + r.base_latency_ms);
                    r.latent_waypoints = r.base_waypoints.clone();
                    r.latent_parsed = Some(false);
                }
                Err(e) => return Err(PolicyError::Model(format!("decision {}: {e}", d.id))),
            }
        }
        task.advance(chunk.len() as u64);
    }
    drop(task);
    summarise(rows, &mut summary);
    Ok(summary)
}

/// The verbalised reasoning of each context (off the action path: not in the latency);
/// all `None` where the student has no verbalizer.
fn verbalise(
    student: &LatentVla,
    ctxs: &[gvla_core::Context],
    s: &mut LatentScoreSummary,
) -> Result<Vec<Option<String>>, PolicyError> {
    if student.verb.is_none() {
        return Ok(vec![None; ctxs.len()]);
    }
    if ctxs.is_empty() {
        return Ok(Vec::new());
    }
    s.verbalized += ctxs.len();
    let items: Vec<_> = ctxs.iter().map(|c| student.vla.prepare(c)).collect();
    let refs: Vec<_> = items.iter().collect();
    let mut out = Vec::with_capacity(ctxs.len());
    for t in student.explain_items(&refs)? {
        match t {
            Ok(text) => out.push(Some(text)),
            Err(PolicyError::Unparseable { text, .. }) => {
                s.verbalizer_unparsed += 1;
                out.push(Some(text));
            }
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// The table-wide numbers over the rows that carry latent columns.
fn summarise(rows: &[ScoredDecision], s: &mut LatentScoreSummary) {
    let done: Vec<&ScoredDecision> = rows.iter().filter(|r| r.latent_ade.is_some()).collect();
    s.rows = done.len();
    let mean = |v: Vec<f64>| gvla_core::mean(&v);
    s.latent_ade_mean = mean(done.iter().filter_map(|r| r.latent_ade).collect());
    s.base_ade_mean = mean(done.iter().map(|r| r.base_ade).collect());
}

impl LatentScoreSummary {
    /// Base vs latent ADE on `long_tail`, the training region's (the one definition: see
    /// [`crate::ScoreSummary::set_long_tail`]), over the rows that carry latent columns.
    pub fn set_long_tail(&mut self, rows: &[ScoredDecision], long_tail: LongTail) {
        let mean = |v: Vec<f64>| gvla_core::mean(&v);
        let tail: Vec<&ScoredDecision> = rows
            .iter()
            .filter(|r| r.latent_ade.is_some() && long_tail.contains(r.base_ade))
            .collect();
        self.long_tail_threshold = Some(long_tail.epsilon_90);
        self.long_tail_n = tail.len();
        self.long_tail_base_ade = mean(tail.iter().map(|r| r.base_ade).collect());
        self.long_tail_latent_ade = mean(tail.iter().filter_map(|r| r.latent_ade).collect());
    }
}
