//! Table 6 on our data, measured in one run on one machine: single-call latency (prefill /
//! decode split) and population / long-tail ADE of the textual teacher, the teacher
//! answer-only (l_s prompt, `ACT` forced at once: 0 reasoning tokens), the teacher's l_b
//! mode and the latent student. Calls are interleaved per context so that load drift on a
//! shared machine hits every tier alike.

use crate::api::{model_err, DecodeOptions, Mode, Policy, PolicyError};
use crate::bench::{summarise, ModeLatency};
use crate::inputs::Prepared;
use crate::latent::policy::LatentVla;
use crate::tokens::tokenizer::ACT;
use crate::vla::decode::{decode_rows, Phase, RowOut};
use crate::vla::micro_vla::MicroVla;
use candle_core::{Device, Tensor};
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
    pub latent: ModeLatency,
    /// Median textual / latent total latency.
    pub textual_over_latent: f64,
    /// Median answer-only / latent total latency.
    pub answer_only_over_latent: f64,
}

/// The teacher answering under l_s with `ACT` forced right after `SLOW`: prefill is the
/// prompt, decode the `ACT` step and the H waypoint tokens.
pub(crate) fn answer_only(
    teacher: &MicroVla,
    items: &[&Prepared],
    opts: &DecodeOptions,
) -> Result<(Vec<RowOut>, f64, f64), PolicyError> {
    let t0 = Instant::now();
    let (mut cache, _, _, _) = teacher.prefill_batch(items, Mode::Slow)?;
    let prefill_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let b = items.len();
    let act = Tensor::from_vec(vec![ACT; b], b, &Device::Cpu).map_err(model_err)?;
    let pos = teacher.instr_position(b)?.squeeze(1).map_err(model_err)?;
    let last = teacher
        .net
        .step(&act, &pos, &mut cache)
        .map_err(model_err)?;
    let steps = teacher.meta().horizons.future_steps;
    let rows = decode_rows(
        &teacher.net,
        &teacher.tok,
        &cache,
        last,
        Phase::Action,
        steps,
        opts,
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

/// Single calls of every tier on every context, interleaved (one warm-up round first).
pub fn bench_tiers(
    teacher: &MicroVla,
    student: &LatentVla,
    ctxs: &[Context],
    opts: &DecodeOptions,
) -> Result<TierLatency, PolicyError> {
    let Some(first) = ctxs.first() else {
        return Err(PolicyError::Input("no contexts to time".into()));
    };
    let mut v: [Vec<Call>; 4] = Default::default();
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
        let (rows, pre, dec) = answer_only(teacher, &[&item], opts)?;
        let n = rows.first().map_or(0, |r| r.codes.len() + 1);
        let z = student.plan(c, Mode::Slow, opts)?;
        if warm {
            continue;
        }
        v[0].push(timed(&f));
        match s {
            Some(s) => v[1].push(s),
            None => bad_textual += 1,
        }
        v[2].push((pre, dec, pre + dec, n));
        v[3].push(timed(&z));
    }
    let [fast, textual, answer, latent] = v.map(|x| summarise(&x, 0));
    let ratio = |a: &ModeLatency| a.total_ms / latent.total_ms.max(1e-9);
    Ok(TierLatency {
        calls: ctxs.len(),
        textual_over_latent: ratio(&textual),
        answer_only_over_latent: ratio(&answer),
        teacher_fast: fast,
        teacher_textual: ModeLatency {
            unparseable: bad_textual,
            ..textual
        },
        teacher_answer_only: answer,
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
    pub latent: TierAdeRow,
}

/// ADE per row of each teacher mode (`None` where it did not parse), batched.
fn teacher_rows(
    teacher: &MicroVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
) -> Result<[Vec<Option<f64>>; 3], PolicyError> {
    let opts = DecodeOptions::default();
    let mut out: [Vec<Option<f64>>; 3] = Default::default();
    for (chunk, fut) in items.chunks(64).zip(future.chunks(64)) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        let fast = teacher.generate(&refs, Mode::Fast, &opts)?.rows;
        let slow = teacher.generate(&refs, Mode::Slow, &opts)?.rows;
        let (answer, _, _) = answer_only(teacher, &refs, &opts)?;
        for (k, rows) in [fast, slow, answer].iter().enumerate() {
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
pub fn eval_tiers(
    teacher: &MicroVla,
    student: &LatentVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    base_ade: &[f64],
    long_tail: Option<LongTail>,
) -> Result<TierAde, PolicyError> {
    let [fast, textual, answer] = teacher_rows(teacher, items, future)?;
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
        latent: row(&latent),
    })
}
