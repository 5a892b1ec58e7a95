//! Batched autoregressive decoding with a grammar: under l_s a row writes words until
//! ACT, then exactly H waypoint tokens; under l_b it writes the waypoint tokens directly.
//! Each [`Row`] keeps its own cache (`RowKv`), so rows join and leave between steps
//! (continuous batching, [`step`]) and a row decodes bit-identically alone or in a batch.
//! The one home of decoding: single calls, scoring batches and the server's batches.
//! A row that reaches the reasoning cap without `ACT` breaks the grammar
//! ([`AtCap::Error`]) or, budget-forced, gets `ACT` there ([`AtCap::ForceAct`]: the
//! teacher capped at a number of textual tokens).

use crate::api::{model_err, DecodeOptions, PolicyError};
use crate::model::net::{Lineage, MicroVlaNet, RowKv};
use crate::model::ops::{exp_in_place, same_bits};
use crate::model::positions::PositionTracker;
use crate::tokens::tokenizer::{Tokenizer, ACT, FAST, PAD, SLOW};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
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

/// The next token among `allowed`: the best one at `temp` ≤ 0, else one drawn in proportion
/// to `e^((l − max)/temp)`, the weights in `weights` (kept by the row across its steps: two
/// allocations per row and step before) and their exponentials `ops::exp64`'s (libm's bits
/// without a libm call per candidate: BENCHMARKS.md, session 26).
fn pick(
    row: &[f32],
    allowed: &[std::ops::Range<u32>],
    temp: f64,
    rng: &mut ChaCha8Rng,
    weights: &mut Vec<f64>,
) -> u32 {
    let cands = || allowed.iter().flat_map(|r| r.clone());
    if temp <= 0.0 {
        let mut best = (f32::NEG_INFINITY, PAD);
        for t in cands() {
            let v = row[t as usize];
            if v > best.0 {
                best = (v, t);
            }
        }
        return best.1;
    }
    let m = cands()
        .map(|t| row[t as usize])
        .fold(f32::NEG_INFINITY, f32::max);
    weights.clear();
    weights.extend(cands().map(|t| ((row[t as usize] - m) as f64) / temp));
    exp_in_place(weights);
    let total: f64 = weights.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (t, wi) in cands().zip(weights.iter()) {
        u -= wi;
        if u <= 0.0 {
            return t;
        }
    }
    cands().last().unwrap_or(PAD)
}

/// One sequence being decoded: its own cache (`RowKv`), grammar state, positions and
/// sampler, so that it can join and leave a batch between steps.
pub(crate) struct Row {
    kv: RowKv,
    /// Final state of the last token fed; `None` while `pending` is still to be fed.
    hidden: Option<Vec<f32>>,
    pending: Option<u32>,
    phase: Phase,
    track: PositionTracker,
    out: RowOut,
    rng: ChaCha8Rng,
    temperature: f64,
    /// The sampler's weights (`pick`), reused across steps.
    weights: Vec<f64>,
    greedy_actions: bool,
    cap: usize,
    at_cap: AtCap,
    deadline: Option<Instant>,
    /// The cache's lineage when the row began (`None`: never stepped as another's twin),
    /// the (token, position) pairs fed since and their running hash: rows of one lineage
    /// that fed the same pairs hold the same cache ([`twins`]).
    lineage: Option<Lineage>,
    fed: Vec<(u32, u32)>,
    fed_hash: u64,
}

impl Row {
    fn new(
        net: &MicroVlaNet,
        tok: &Tokenizer,
        mut kv: RowKv,
        instr: u32,
        opts: &DecodeOptions,
    ) -> Self {
        // The longest continuation: the instruction, the thought up to its cap and its
        // end, the action positions, the end of the answer.
        let cfg = net.config();
        // Saturating: the cap is a user's number (`--max-reasoning-tokens`).
        let thought = if instr == SLOW {
            opts.max_reasoning_tokens.saturating_add(1)
        } else {
            0
        };
        let room = thought
            .saturating_add(cfg.action_positions + 2)
            .min(cfg.max_seq.saturating_sub(kv.len()));
        kv.reserve(cfg.d_model, room);
        Self {
            lineage: kv.lineage(),
            fed: Vec::with_capacity(room),
            fed_hash: 0,
            kv,
            hidden: None,
            pending: None,
            phase: if instr == SLOW {
                Phase::Thought
            } else {
                Phase::Action
            },
            track: PositionTracker::new(net.config(), tok),
            out: RowOut::default(),
            rng: ChaCha8Rng::seed_from_u64(opts.seed),
            temperature: opts.temperature,
            weights: Vec::new(),
            greedy_actions: opts.greedy_actions,
            cap: opts.max_reasoning_tokens,
            at_cap: AtCap::Error,
            deadline: opts.deadline,
        }
    }

    /// A row whose cache ends with the instruction `instr` (`FAST` or `SLOW`), `hidden`
    /// being the final state after it.
    pub(crate) fn after_instruction(
        net: &MicroVlaNet,
        tok: &Tokenizer,
        kv: RowKv,
        hidden: Vec<f32>,
        instr: u32,
        opts: &DecodeOptions,
    ) -> Self {
        let mut row = Self::new(net, tok, kv, instr, opts);
        row.track.next(instr);
        row.hidden = Some(hidden);
        row
    }

    /// A row whose cache ends with the shared prefix: `instr` is fed at its first step
    /// (l_s after the prefix that l_b was prefilled with).
    pub(crate) fn before_instruction(
        net: &MicroVlaNet,
        tok: &Tokenizer,
        kv: RowKv,
        instr: u32,
        opts: &DecodeOptions,
    ) -> Self {
        let mut row = Self::new(net, tok, kv, instr, opts);
        row.pending = Some(instr);
        row
    }

    /// Counts `token` fed at `pos` into the row's record of what its cache holds.
    fn feed(&mut self, token: u32, pos: u32) {
        self.fed.push((token, pos));
        let x = (u64::from(token) << 32) | u64::from(pos);
        // FxHash's step: a cheap mix, only to find candidates (equality is checked whole).
        self.fed_hash = (self.fed_hash.rotate_left(5) ^ x).wrapping_mul(0x517c_c1b7_2722_0a95);
    }

    /// Picks the next token from `logits` under the grammar; `None` when the row is done.
    fn advance(&mut self, logits: &[f32], tok: &Tokenizer, steps: usize) -> Option<u32> {
        let (temp, rng, w) = (self.temperature, &mut self.rng, &mut self.weights);
        match self.phase {
            Phase::Thought => {
                let t = pick(logits, &[tok.word_range(), ACT..ACT + 1], temp, rng, w);
                if t == ACT {
                    self.phase = Phase::Action;
                } else if self.out.thought.len() >= self.cap && self.at_cap == AtCap::ForceAct {
                    self.phase = Phase::Action;
                    return Some(ACT);
                } else if self.out.thought.len() >= self.cap {
                    let cap = self.cap;
                    self.out.error = Some(format!("no end of reasoning within {cap} tokens"));
                    self.phase = Phase::Done;
                    return None;
                } else {
                    self.out.thought.push(t);
                }
                Some(t)
            }
            Phase::Action => {
                let temp = if self.greedy_actions { 0.0 } else { temp };
                let t = pick(logits, &[tok.action_range()], temp, rng, w);
                self.out.codes.extend(tok.code_of(t));
                if self.out.codes.len() >= steps {
                    self.phase = Phase::Done;
                    return None;
                }
                Some(t)
            }
            Phase::Done => None,
        }
    }
}

/// For each of `rows` (those `keep` selects), the first earlier one it is a twin of: the same
/// lineage and the same pairs fed since (with `state`, the same final state too, bit for
/// bit; the hash only finds the candidate, the pairs are compared whole). The decoder
/// computes a twin group once, for its first row, and copies the result into the others.
/// Exact: a row's step does not depend on the other rows of its batch, so a twin's step
/// would give the bits of its first row's. Why: the chains of a slow decision start from one cache and
/// agree on their first tokens, 10–11 % of their row steps (BENCHMARKS.md, session 30).
fn twins<K>(rows: &[(K, Row)], state: bool, keep: impl Fn(&Row) -> bool) -> Vec<Option<usize>> {
    let mut first: HashMap<(Lineage, u64, usize), usize> = HashMap::new();
    let mut out = vec![None; rows.len()];
    for (i, (_, r)) in rows.iter().enumerate() {
        let Some(lin) = r.lineage.filter(|_| keep(r)) else {
            continue;
        };
        let key = (lin, r.fed_hash, r.fed.len());
        match first.get(&key) {
            Some(&j) if twin_of(r, &rows[j].1, state) => out[i] = Some(j),
            Some(_) => {}
            None => {
                first.insert(key, i);
            }
        }
    }
    out
}

/// Whether `r` is a twin of `first`, which has the same [`twins`] key (lineage, hash, length).
fn twin_of(r: &Row, first: &Row, state: bool) -> bool {
    let same_state = match (r.hidden.as_deref(), first.hidden.as_deref()) {
        (Some(a), Some(b)) => same_bits(a, b),
        _ => false,
    };
    r.fed == first.fed && (!state || same_state)
}

/// What left the batch at a step: the row's key and its output, or the deadline it missed.
pub(crate) type Finished<K> = Vec<(K, Result<RowOut, PolicyError>)>;

/// One decode step of every row in `rows` (continuous batching: the caller adds rows
/// between steps): rows past their deadline leave with `DeadlineExceeded`; rows with a
/// state pick their next token (one batched logits matmul, [`pick_all`]), and those that
/// finish leave; then every remaining row feeds its next token in one batched
/// [`MicroVlaNet::step_rows`] ([`feed_all`]). Twins ([`twins`]) are computed once.
pub(crate) fn step<K>(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    steps: usize,
    rows: &mut Vec<(K, Row)>,
) -> Result<Finished<K>, PolicyError> {
    let now = Instant::now();
    let mut left = Vec::new();
    let (late, kept): (Vec<_>, Vec<_>) = std::mem::take(rows)
        .into_iter()
        .partition(|(_, r)| r.deadline.is_some_and(|d| now > d));
    *rows = kept;
    for (k, _) in late {
        left.push((k, Err(PolicyError::DeadlineExceeded { stage: "decode" })));
    }
    pick_all(net, tok, steps, rows)?;
    let (done, going): (Vec<_>, Vec<_>) = std::mem::take(rows)
        .into_iter()
        .partition(|(_, r)| r.pending.is_none());
    *rows = going;
    left.extend(done.into_iter().map(|(k, r)| (k, Ok(r.out))));
    if !rows.is_empty() {
        feed_all(net, rows)?;
    }
    Ok(left)
}

/// Every row with a final state picks its next token: one batched logits matmul over the
/// first row of each twin group ([`twins`]), whose logits its twins share.
fn pick_all<K>(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    steps: usize,
    rows: &mut [(K, Row)],
) -> Result<(), PolicyError> {
    let twin = twins(rows, true, |r| r.hidden.is_some());
    let d = net.config().d_model;
    let mut slot = vec![usize::MAX; rows.len()];
    let mut ready = Vec::new();
    for (i, (_, r)) in rows.iter().enumerate() {
        match (r.hidden.as_deref(), twin[i]) {
            (Some(_), Some(j)) => slot[i] = slot[j],
            (Some(h), None) => {
                slot[i] = ready.len() / d;
                ready.extend_from_slice(h);
            }
            (None, _) => {}
        }
    }
    if ready.is_empty() {
        return Ok(());
    }
    let n = ready.len() / d;
    let h = Tensor::from_vec(ready, (n, d), &Device::Cpu).map_err(model_err)?;
    let logits: Vec<Vec<f32>> = net
        .row_logits(&h)
        .and_then(|l| l.to_vec2())
        .map_err(model_err)?;
    for ((_, r), &s) in rows
        .iter_mut()
        .zip(&slot)
        .filter(|((_, r), _)| r.hidden.is_some())
    {
        let l = logits
            .get(s)
            .ok_or(PolicyError::Model("logits rows".into()))?;
        r.hidden = None;
        r.pending = r.advance(l, tok, steps);
    }
    Ok(())
}

/// Every row feeds its pending token: one batched [`MicroVlaNet::step_rows`] over the first
/// row of each twin group ([`twins`]); a twin copies that row's new position and state.
fn feed_all<K>(net: &MicroVlaNet, rows: &mut [(K, Row)]) -> Result<(), PolicyError> {
    for (_, r) in rows.iter_mut() {
        let t = r.pending.take().unwrap_or(PAD);
        let p = r.track.next(t);
        r.feed(t, p);
    }
    let twin = twins(rows, false, |_| true);
    let mut tokens = Vec::with_capacity(rows.len());
    let mut pos = Vec::with_capacity(rows.len());
    let mut kvs: Vec<&mut RowKv> = Vec::with_capacity(rows.len());
    let firsts = rows.iter_mut().zip(&twin).filter(|(_, t)| t.is_none());
    for ((_, r), _) in firsts {
        let &(t, p) = r
            .fed
            .last()
            .ok_or(PolicyError::Model("row fed nothing".into()))?;
        tokens.push(t);
        pos.push(p);
        kvs.push(&mut r.kv);
    }
    let hidden: Vec<Vec<f32>> = net
        .step_rows(&tokens, &pos, &mut kvs)
        .and_then(|h| h.to_vec2())
        .map_err(model_err)?;
    let mut hidden = hidden.into_iter();
    for i in 0..rows.len() {
        match twin[i] {
            None => rows[i].1.hidden = hidden.next(),
            Some(j) => {
                let (head, tail) = rows.split_at_mut(i);
                let (first, me) = (&head[j].1, &mut tail[0].1);
                me.kv.push_last_of(&first.kv).map_err(model_err)?;
                me.hidden.clone_from(&first.hidden);
            }
        }
    }
    Ok(())
}

/// Steps `rows` until every one has left; outputs in key order (keys `0..rows.len()`).
/// A missed deadline fails the whole call, as it would a single decode.
pub(crate) fn run_rows(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    steps: usize,
    mut rows: Vec<(usize, Row)>,
) -> Result<Vec<RowOut>, PolicyError> {
    let mut out = vec![RowOut::default(); rows.len()];
    while !rows.is_empty() {
        for (i, r) in step(net, tok, steps, &mut rows)? {
            out[i] = r?;
        }
    }
    Ok(out)
}

/// Decodes from `hidden [B, d]` (the state after the instruction each row of `kvs` ended
/// with) until every row is done.
pub(crate) fn decode_rows(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    kvs: Vec<RowKv>,
    hidden: Tensor,
    start: Phase,
    steps: usize,
    opts: &DecodeOptions,
) -> Result<Vec<RowOut>, PolicyError> {
    decode_rows_at_cap(net, tok, kvs, hidden, (start, AtCap::Error), steps, opts)
}

/// [`decode_rows`] with the reasoning cap's rule given: `(start, at_cap)`.
pub(crate) fn decode_rows_at_cap(
    net: &MicroVlaNet,
    tok: &Tokenizer,
    kvs: Vec<RowKv>,
    hidden: Tensor,
    (start, at_cap): (Phase, AtCap),
    steps: usize,
    opts: &DecodeOptions,
) -> Result<Vec<RowOut>, PolicyError> {
    let instr = if start == Phase::Thought { SLOW } else { FAST };
    let states: Vec<Vec<f32>> = hidden.to_vec2().map_err(model_err)?;
    let rows = kvs
        .into_iter()
        .zip(states)
        .map(|(kv, h)| {
            let mut row = Row::after_instruction(net, tok, kv, h, instr, opts);
            row.at_cap = at_cap;
            row
        })
        .enumerate()
        .collect();
    run_rows(net, tok, steps, rows)
}

#[cfg(test)]
#[path = "decode_tests.rs"]
mod tests;
