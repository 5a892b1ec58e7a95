//! Table 6 on our data, measured in one run on one machine: single-call latency (prefill /
//! decode split) and population / long-tail ADE of the textual teacher, the teacher
//! answer-only (l_s prompt, `ACT` forced at once: 0 reasoning tokens), the teacher capped at
//! M textual tokens (`ACT` forced after at most M words; M = the student's latents), the
//! teacher's l_b mode and the latent student. Answer-only and capped are one mechanism,
//! [`capped_reasoning`] with a cap of 0 or M. Calls are interleaved per context so that load drift on a
//! shared machine hits every tier alike.

use crate::api::{DecodeOptions, Mode, Policy, PolicyError};
use crate::bench::{summarise, ModeLatency};
use crate::inputs::Prepared;
use crate::latent::policy::LatentVla;
use crate::vla::decode::{decode_rows_at_cap, AtCap, Phase, RowOut};
use crate::vla::micro_vla::MicroVla;
use gvla_core::{Context, LongTail, Waypoint};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Latency of every tier over the same contexts (medians of single calls, ms).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TierLatency {
    pub calls: usize,
    pub teacher_fast: ModeLatency,
    pub teacher_textual: ModeLatency,
    pub teacher_answer_only: ModeLatency,
    /// The teacher with its reasoning cut after `capped_tokens` words and `ACT` forced.
    #[serde(default)]
    pub teacher_capped: ModeLatency,
    #[serde(default)]
    pub capped_tokens: usize,
    pub latent: ModeLatency,
    /// Median textual / latent total latency.
    pub textual_over_latent: f64,
    /// Median answer-only / latent total latency.
    pub answer_only_over_latent: f64,
    /// Median capped / latent total latency.
    #[serde(default)]
    pub capped_over_latent: f64,
}

/// The teacher under l_s with its chain of thought cut after at most `cap` words and `ACT`
/// forced there (budget forcing; a row that writes `ACT` earlier keeps its own end):
/// `cap = 0` is answer-only, `ACT` right after `SLOW`. Prefill is the prompt, decode the
/// words, `ACT` and the H waypoint tokens.
pub(crate) fn capped_reasoning(
    teacher: &MicroVla,
    items: &[&Prepared],
    opts: &DecodeOptions,
    cap: usize,
) -> Result<(Vec<RowOut>, f64, f64), PolicyError> {
    let t0 = Instant::now();
    let (cache, last, _, _) = teacher.prefill_batch(items, Mode::Slow)?;
    let prefill_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let capped = DecodeOptions {
        max_reasoning_tokens: cap,
        ..opts.clone()
    };
    let rows = decode_rows_at_cap(
        &teacher.net,
        &teacher.tok,
        cache,
        last,
        (Phase::Thought, AtCap::ForceAct),
        teacher.meta().horizons.future_steps,
        &capped,
    )?;
    Ok((rows, prefill_ms, t1.elapsed().as_secs_f64() * 1e3))
}

type Call = (f64, f64, f64, usize);

fn timed(p: &crate::api::PlanOutput) -> Call {
    let t = p.timings;
    (
        t.prefill_ms,
        t.decode_ms,
        t.total_ms,
        p.tokens.reasoning + p.tokens.action,
    )
}

/// One budget-forced teacher call ([`capped_reasoning`]) as a timed call.
fn capped_call(
    teacher: &MicroVla,
    item: &Prepared,
    opts: &DecodeOptions,
    cap: usize,
) -> Result<Call, PolicyError> {
    let (rows, pre, dec) = capped_reasoning(teacher, &[item], opts, cap)?;
    // Generated tokens: the words, `ACT`, the waypoints.
    let n = rows
        .first()
        .map_or(0, |r| r.thought.len() + 1 + r.codes.len());
    Ok((pre, dec, pre + dec, n))
}

/// Single calls of every tier on every context, interleaved (one warm-up round first);
/// `cap` is the capped teacher's word budget (the student's M).
pub fn bench_tiers(
    teacher: &MicroVla,
    student: &LatentVla,
    ctxs: &[Context],
    opts: &DecodeOptions,
    cap: usize,
) -> Result<TierLatency, PolicyError> {
    let Some(first) = ctxs.first() else {
        return Err(PolicyError::Input("no contexts to time".into()));
    };
    let mut v: [Vec<Call>; 5] = Default::default();
    let mut bad_textual = 0;
    for (i, c) in std::iter::once(first).chain(ctxs).enumerate() {
        let warm = i == 0;
        let f = teacher.plan(c, Mode::Fast, opts)?;
        let s = match teacher.plan(c, Mode::Slow, opts) {
            Ok(p) => Some(timed(&p)),
            Err(PolicyError::Unparseable { .. }) => None,
            Err(e) => return Err(e),
        };
        let item = teacher.prepare(c);
        let answer = capped_call(teacher, &item, opts, 0)?;
        let capped = capped_call(teacher, &item, opts, cap)?;
        let z = student.plan(c, Mode::Slow, opts)?;
        if warm {
            continue;
        }
        v[0].push(timed(&f));
        match s {
            Some(s) => v[1].push(s),
            None => bad_textual += 1,
        }
        v[2].push(answer);
        v[3].push(capped);
        v[4].push(timed(&z));
    }
    let [fast, textual, answer, capped, latent] = v.map(|x| summarise(&x, 0));
    let ratio = |a: &ModeLatency| a.total_ms / latent.total_ms.max(1e-9);
    Ok(TierLatency {
        calls: ctxs.len(),
        textual_over_latent: ratio(&textual),
        answer_only_over_latent: ratio(&answer),
        capped_over_latent: ratio(&capped),
        capped_tokens: cap,
        teacher_fast: fast,
        teacher_textual: ModeLatency {
            unparseable: bad_textual,
            ..textual
        },
        teacher_answer_only: answer,
        teacher_capped: capped,
        latent,
    })
}

/// Mean ADE of one tier over all validation decisions and over their long tail.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TierAdeRow {
    pub all: f64,
    pub long_tail: f64,
    /// Share of outputs that parsed (the others count at the base plan's ADE).
    pub parse_rate: f64,
}

/// Population and long-tail ADE of every tier on one validation set.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TierAde {
    pub n: usize,
    pub long_tail: Option<LongTail>,
    pub long_tail_n: usize,
    pub base: TierAdeRow,
    pub teacher_fast: TierAdeRow,
    pub teacher_textual: TierAdeRow,
    pub teacher_answer_only: TierAdeRow,
    /// The teacher capped at M textual tokens (`ACT` forced), M = the student's latents.
    #[serde(default)]
    pub teacher_capped: TierAdeRow,
    pub latent: TierAdeRow,
}

/// ADE per row of each teacher mode (`None` where it did not parse), batched: fast,
/// textual, answer-only, capped at `cap` words.
fn teacher_rows(
    teacher: &MicroVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    cap: usize,
) -> Result<[Vec<Option<f64>>; 4], PolicyError> {
    let opts = DecodeOptions::default();
    let mut out: [Vec<Option<f64>>; 4] = Default::default();
    for (chunk, fut) in items.chunks(64).zip(future.chunks(64)) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        let fast = teacher.generate(&refs, Mode::Fast, &opts)?.rows;
        let slow = teacher.generate(&refs, Mode::Slow, &opts)?.rows;
        let (answer, _, _) = capped_reasoning(teacher, &refs, &opts, 0)?;
        let (capped, _, _) = capped_reasoning(teacher, &refs, &opts, cap)?;
        for (k, rows) in [fast, slow, answer, capped].iter().enumerate() {
            for ((row, it), f) in rows.iter().zip(chunk).zip(fut) {
                let w = teacher
                    .book
                    .decode(&it.raw_history, &row.codes)
                    .filter(|w| row.error.is_none() && w.len() == f.len());
                out[k].push(w.and_then(|w| gvla_core::ade(&w, f)));
            }
        }
    }
    Ok(out)
}

/// Every tier's ADE on `items` (with `future`); `base_ade` is the base policy's ADE of each
/// (the long-tail membership, [`LongTail::contains`], and the fallback of an unparseable row).
/// The capped teacher's budget is the student's M.
pub fn eval_tiers(
    teacher: &MicroVla,
    student: &LatentVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    base_ade: &[f64],
    long_tail: Option<LongTail>,
) -> Result<TierAde, PolicyError> {
    let cap = student.latent_config().latents;
    let [fast, textual, answer, capped] = teacher_rows(teacher, items, future, cap)?;
    let mut latent = Vec::with_capacity(items.len());
    for (chunk, fut) in items.chunks(64).zip(future.chunks(64)) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        let g = student.latent_batch(&refs, &DecodeOptions::default())?;
        for (p, f) in g.plans.iter().zip(fut) {
            latent.push(p.as_ref().and_then(|w| gvla_core::ade(w, f)));
        }
    }
    let tail: Vec<bool> = base_ade
        .iter()
        .map(|&a| long_tail.is_some_and(|lt| lt.contains(a)))
        .collect();
    let row = |v: &[Option<f64>]| {
        let filled: Vec<f64> = v
            .iter()
            .zip(base_ade)
            .map(|(a, &b)| gvla_core::slow_or_fallback(*a, b))
            .collect();
        let on_tail: Vec<f64> = filled
            .iter()
            .zip(&tail)
            .filter(|(_, t)| **t)
            .map(|(a, _)| *a)
            .collect();
        TierAdeRow {
            all: gvla_core::mean(&filled).unwrap_or(f64::NAN),
            long_tail: gvla_core::mean(&on_tail).unwrap_or(f64::NAN),
            parse_rate: v.iter().filter(|a| a.is_some()).count() as f64 / v.len().max(1) as f64,
        }
    };
    let base: Vec<Option<f64>> = base_ade.iter().map(|&a| Some(a)).collect();
    Ok(TierAde {
        n: items.len(),
        long_tail,
        long_tail_n: tail.iter().filter(|t| **t).count(),
        base: row(&base),
        teacher_fast: row(&fast),
        teacher_textual: row(&textual),
        teacher_answer_only: row(&answer),
        teacher_capped: row(&capped),
        latent: row(&latent),
    })
}
