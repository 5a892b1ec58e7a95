//! Batched, lock-step autoregressive decoding with a KV cache and a grammar: under l_s a
//! row writes words until ACT, then exactly H waypoint tokens; under l_b it writes the
//! waypoint tokens directly. Rows that finish early feed PAD (their outputs are ignored),
//! so every row sees the same positions as it would alone. A row that reaches the reasoning
//! cap without `ACT` breaks the grammar ([`AtCap::Error`]) or, budget-forced, gets `ACT`
//! there ([`AtCap::ForceAct`]: the teacher capped at a number of textual tokens).

use crate::api::{model_err, DecodeOptions, PolicyError};
use crate::model::net::{KvCache, MicroVlaNet};
use crate::model::positions::PositionTracker;
use crate::tokens::tokenizer::{Tokenizer, ACT, FAST, PAD, SLOW};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Phase {
    Thought,
    Action,
    Done,
}

/// What a row does at the reasoning cap (`max_reasoning_tokens`) without having written `ACT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum AtCap {
    /// The row broke the grammar: `RowOut::error`, no plan.
    Error,
    /// `ACT` is forced in place of the next word, and the row goes on to its waypoints.
    ForceAct,
}

/// What one row generated.
#[derive(Debug, Clone, Default)]
pub(crate) struct RowOut {
    pub thought: Vec<u32>,
    pub codes: Vec<u32>,
    /// Set when the row broke the grammar (no ACT within the reasoning cap).
    pub error: Option<String>,
}

fn pick(row: &[f32], allowed: &[std::ops::Range<u32>], temp: f64, rng: &mut ChaCha8Rng) -> u32 {
    let cands = allowed.iter().flat_map(|r| r.clone());
    if temp <= 0.0 {
        let mut best = (f32::NEG_INFINITY, PAD);
        for t in cands {
            let v = row[t as usize];
            if v > best.0 {
                best = (v, t);
            }
        }
        return best.1;
    }
    let ids: Vec<u32> = cands.collect();
    let m = ids
        .iter()
        .map(|&t| row[t as usize])
        .fold(f32::NEG_INFINITY, f32::max);
    let w: Vec<f64> = ids
        .iter()
        .map(|&t| (((row[t as usize] - m) as f64) / temp).exp())
        .collect();
    let total: f64 = w.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (i, wi) in w.iter().enumerate() {
        u -= wi;
        if u <= 0.0 {
            return ids[i];
        }
    }
    ids.last().copied().unwrap_or(PAD)
}

/// Decodes from `hidden [B, d]` (the state after the instruction) until every row is done.
pub(crate) fn decode_rows(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    cache: &mut KvCache,
    hidden: Tensor,
    start: Phase,
    steps: usize,
    opts: &DecodeOptions,
) -> Result<Vec<RowOut>, PolicyError> {
    decode_rows_at_cap(net, tok, cache, hidden, (start, AtCap::Error), steps, opts)
}

/// [`decode_rows`] with the reasoning cap's rule given: `(start, at_cap)`.
pub(crate) fn decode_rows_at_cap(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    cache: &mut KvCache,
    hidden: Tensor,
    (start, at_cap): (Phase, AtCap),
    steps: usize,
    opts: &DecodeOptions,
) -> Result<Vec<RowOut>, PolicyError> {
    let b = hidden.dim(0).map_err(model_err)?;
    let mut phase = vec![start; b];
    let mut out = vec![RowOut::default(); b];
    let mut rngs: Vec<ChaCha8Rng> = (0..b)
        .map(|_| ChaCha8Rng::seed_from_u64(opts.seed))
        .collect();
    // Each row's position ids, from the instruction the prefill ended with.
    let instr = if start == Phase::Thought { SLOW } else { FAST };
    let mut tracks: Vec<PositionTracker> = (0..b)
        .map(|_| {
            let mut t = PositionTracker::new(net.config(), tok);
            t.next(instr);
            t
        })
        .collect();
    let thought_allowed = [tok.word_range(), ACT..ACT + 1];
    let action_allowed = [tok.action_range()];
    let mut hidden = hidden;
    let cap = opts.max_reasoning_tokens;
    loop {
        if let Some(d) = opts.deadline {
            if Instant::now() > d {
                return Err(PolicyError::DeadlineExceeded { stage: "decode" });
            }
        }
        let logits = net.logits(&hidden).map_err(model_err)?;
        let rows: Vec<Vec<f32>> = logits.to_vec2().map_err(model_err)?;
        let mut next = vec![PAD; b];
        for i in 0..b {
            match phase[i] {
                Phase::Thought => {
                    let t = pick(&rows[i], &thought_allowed, opts.temperature, &mut rngs[i]);
                    next[i] = t;
                    if t == ACT {
                        phase[i] = Phase::Action;
                    } else if out[i].thought.len() >= cap && at_cap == AtCap::ForceAct {
                        next[i] = ACT;
                        phase[i] = Phase::Action;
                    } else if out[i].thought.len() >= cap {
                        out[i].error = Some(format!("no end of reasoning within {cap} tokens"));
                        phase[i] = Phase::Done;
                    } else {
                        out[i].thought.push(t);
                    }
                }
                Phase::Action => {
                    let t = pick(&rows[i], &action_allowed, opts.temperature, &mut rngs[i]);
                    next[i] = t;
                    out[i].codes.extend(tok.code_of(t));
                    if out[i].codes.len() >= steps {
                        phase[i] = Phase::Done;
                    }
                }
                Phase::Done => {}
            }
        }
        if phase.iter().all(|p| *p == Phase::Done) {
            return Ok(out);
        }
        let pos: Vec<u32> = next
            .iter()
            .zip(&mut tracks)
            .map(|(&t, tr)| tr.next(t))
            .collect();
        let pos = Tensor::from_vec(pos, b, &Device::Cpu).map_err(model_err)?;
        let t = Tensor::from_vec(next, b, &Device::Cpu)
            .and_then(|t| t.to_dtype(DType::U32))
            .map_err(model_err)?;
        hidden = net.step(&t, &pos, cache).map_err(model_err)?;
    }
}
