//! [`HybridBatch`]: the hybrid policy over a continuous batch of the base policy
//! ([`gvla_policy::DecodeBatch`]). Decisions are admitted in groups (prefill, governor
//! score, route), then every fast, slow and eager-fast decode of every admitted decision
//! advances one token per [`HybridBatch::step`]: finished decodes leave, newly admitted
//! ones join at the next step. Each decision's answer is the one [`HybridPolicy::plan`]
//! gives alone (same routing, same plans, same fallback rule); the deadline bounds each
//! decision's own slow decode, which leaves the batch at the first step past it.
//!
//! Batched where the modes share weights (`SlowPath::SharedKv`); a hybrid with a separate
//! reasoner, a latent tier or the injected slow delay has no batch
//! ([`HybridPolicy::batch`] is `None`) and plans one decision at a time.

use crate::hybrid::{fallback_of, missed_at_start, ms, Routed};
use crate::output::{HybridOutput, HybridTimings, RouteMode, SlowPath};
use crate::{HybridError, HybridPolicy};
use gvla_core::Context;
use gvla_governor::Tier;
use gvla_policy::{DecodeBatch, Mode, PlanOutput, PolicyError, SeqId};
use std::collections::HashMap;
use std::time::Instant;

/// One decision to admit: the caller's key, its context, mode and deadline.
pub struct BatchRequest<'c> {
    pub key: u64,
    pub ctx: &'c Context,
    pub mode: RouteMode,
    pub deadline: Option<Instant>,
}

/// Decisions that left the batch: the caller's key and the answer.
pub type Answers = Vec<(u64, Result<HybridOutput, HybridError>)>;

/// A decode of a decision: not started, running as a sequence, or done.
enum Decode {
    Idle,
    Running(SeqId),
    Done(Result<PlanOutput, PolicyError>),
}

/// An admitted decision.
struct Pending {
    routed: Routed,
    parked: SeqId,
    t0: Instant,
    timings: HybridTimings,
    fast: Decode,
    slow: Decode,
    slow_started: Option<Instant>,
}

/// The hybrid policy over a continuous batch (see the module doc).
pub struct HybridBatch<'a> {
    hybrid: &'a HybridPolicy,
    dec: Box<dyn DecodeBatch + 'a>,
    pending: HashMap<u64, Pending>,
    /// Running sequence -> (decision key, which decode).
    seqs: HashMap<SeqId, (u64, Mode)>,
}

impl HybridPolicy {
    /// A continuous batch over this hybrid, where it can batch (shared weights, no latent
    /// tier, no injected delay, a base policy that batches); `None` otherwise.
    pub fn batch(&self) -> Option<HybridBatch<'_>> {
        let batchable = self.slow_path() == SlowPath::SharedKv
            && self.latent().is_none()
            && !self.has_slow_delay();
        let dec = batchable.then(|| self.base().decode_batch()).flatten()?;
        Some(HybridBatch {
            hybrid: self,
            dec,
            pending: HashMap::new(),
            seqs: HashMap::new(),
        })
    }
}

impl<'a> HybridBatch<'a> {
    /// Decisions admitted and not yet answered.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Decodes that the next step runs (the decode batch size).
    pub fn running(&self) -> usize {
        self.dec.running()
    }

    /// How many more decisions to admit now: the batch holds at most `max_batch`
    /// decisions, and new ones only as far as their decode rows, counted at the most a
    /// decision can take (its slow decode's rows and its fast plan's), stay within
    /// `max_rows` — though an empty batch always takes one. Rows, not only decisions,
    /// because a slow decision of a consensus checkpoint decodes several rows, every step
    /// reads every row's whole cache, and past a few dozen long rows those caches no
    /// longer fit the CPU's: a step then costs more per row than a smaller batch's
    /// (BENCHMARKS.md, "Session 25: the batching benchmark").
    pub fn room(&self, max_batch: usize, max_rows: usize) -> usize {
        let decisions = max_batch.saturating_sub(self.pending());
        let opts = &self.hybrid.config().decode;
        let widest =
            self.dec.rows_per_decode(Mode::Slow, opts) + self.dec.rows_per_decode(Mode::Fast, opts);
        let by_rows = max_rows.saturating_sub(self.running()) / widest.max(1);
        let floor = usize::from(self.pending() == 0);
        decisions.min(by_rows.max(floor))
    }

    /// Prefills `reqs` (each on its own: see `gvla_policy`'s `MicroBatch`), scores them
    /// together (`Router::score_each`: each score the bits it gets alone, the router's
    /// weights read once for several), routes them and starts their decodes. Returns the
    /// decisions that are answered already (refused modes, model errors).
    pub fn admit(&mut self, reqs: &[BatchRequest<'_>]) -> Answers {
        let mut answers = Vec::new();
        let t0 = Instant::now();
        let ctxs: Vec<&Context> = reqs.iter().map(|r| r.ctx).collect();
        let parked = match self.dec.prefill(&ctxs) {
            Ok(p) => p,
            Err(e) => {
                let msg = e.to_string();
                for r in reqs {
                    let e = PolicyError::Model(msg.clone());
                    answers.push((r.key, Err(HybridError::Base(e))));
                }
                return answers;
            }
        };
        let t = Instant::now();
        let embeddings: Vec<&[f32]> = parked.iter().map(|p| p.embedding.as_slice()).collect();
        let scores = self.hybrid.router().score_each(&embeddings);
        // Each decision waited for the whole group's scores, as for the group's prefill
        // (`Parked::prefill_ms`).
        let governor_ms = ms(t.elapsed());
        for ((r, p), score) in reqs.iter().zip(parked).zip(scores) {
            match self.route(r, p, (score, governor_ms), t0) {
                Err(e) => answers.push((r.key, Err(e))),
                // A slow path refused at its start (deadline) may be complete already.
                Ok(()) => answers.extend(self.advance(r.key).map(|a| (r.key, a))),
            }
        }
        answers
    }

    /// Routes an admitted decision on its score (and the group's scoring time) and starts
    /// its decodes.
    fn route(
        &mut self,
        r: &BatchRequest<'_>,
        p: gvla_policy::Parked,
        (scored, governor_ms): (Result<f64, gvla_governor::GovernorError>, f64),
        t0: Instant,
    ) -> Result<(), HybridError> {
        let h = self.hybrid;
        let tier = scored.map_err(HybridError::from).and_then(|score| {
            h.tier_of(r.mode, score, h.router().threshold())
                .map(|tier| (score, tier))
        });
        let (score, tier) = match tier {
            Ok(st) => st,
            Err(e) => {
                self.dec.release(p.id);
                return Err(e);
            }
        };
        let mut d = Pending {
            routed: Routed {
                mode: r.mode,
                tier,
                score,
                deadline: r.deadline,
            },
            parked: p.id,
            t0,
            timings: HybridTimings {
                prefill_ms: p.prefill_ms,
                governor_ms,
                ..HybridTimings::default()
            },
            fast: Decode::Idle,
            slow: Decode::Idle,
            slow_started: None,
        };
        if tier == Tier::Fast || h.eager(r.deadline) {
            d.fast = self.start(r.key, p.id, Mode::Fast, None)?;
        }
        if tier != Tier::Fast {
            d.slow_started = Some(Instant::now());
            d.slow = match missed_at_start(r.deadline) {
                Some(e) => Decode::Done(Err(e)),
                None => self.start(r.key, p.id, Mode::Slow, r.deadline)?,
            };
        }
        self.pending.insert(r.key, d);
        Ok(())
    }

    fn start(
        &mut self,
        key: u64,
        parked: SeqId,
        mode: Mode,
        deadline: Option<Instant>,
    ) -> Result<Decode, HybridError> {
        let h = self.hybrid;
        let opts = match mode {
            Mode::Fast => h.fast_options(),
            Mode::Slow => h.slow_options(deadline),
        };
        let id = self
            .dec
            .start(parked, mode, &opts)
            .map_err(HybridError::Base)?;
        self.seqs.insert(id, (key, mode));
        Ok(Decode::Running(id))
    }

    /// One token of every running decode; answers the decisions that are complete.
    pub fn step(&mut self) -> Result<Answers, HybridError> {
        let finished = self.dec.step().map_err(HybridError::Base)?;
        let mut touched = Vec::with_capacity(finished.len());
        for (id, result) in finished {
            let Some((key, mode)) = self.seqs.remove(&id) else {
                continue;
            };
            if let Some(d) = self.pending.get_mut(&key) {
                match mode {
                    Mode::Fast => d.fast = Decode::Done(result),
                    Mode::Slow => d.slow = Decode::Done(result),
                }
                touched.push(key);
            }
        }
        let mut answers = Vec::new();
        for key in touched {
            if let Some(a) = self.advance(key) {
                answers.push((key, a));
            }
        }
        Ok(answers)
    }

    /// Moves decision `key` on after one of its decodes finished: its answer when it is
    /// complete, else `None` (a lazy fast plan is started after a failed slow decode).
    fn advance(&mut self, key: u64) -> Option<Result<HybridOutput, HybridError>> {
        let d = self.pending.get_mut(&key)?;
        if let (Decode::Done(_), Some(t)) = (&d.slow, d.slow_started) {
            d.timings.decode_slow_ms.get_or_insert(ms(t.elapsed()));
        }
        let slow_ok = matches!(d.slow, Decode::Done(Ok(_)));
        let slow_failed = matches!(d.slow, Decode::Done(Err(_)));
        if slow_failed && matches!(d.fast, Decode::Idle) {
            // Lazy: the fast plan after the failed slow attempt, from the parked prefill
            // (the single path prefills afresh: the same bits, see `MicroBatch`).
            let parked = d.parked;
            return match self.start(key, parked, Mode::Fast, None) {
                Ok(run) => {
                    if let Some(d) = self.pending.get_mut(&key) {
                        d.fast = run;
                    }
                    None
                }
                Err(e) => {
                    self.close(key);
                    Some(Err(e))
                }
            };
        }
        let complete = match d.routed.tier {
            Tier::Fast => matches!(d.fast, Decode::Done(_)),
            _ => slow_ok || (slow_failed && matches!(d.fast, Decode::Done(_))),
        };
        if !complete {
            return None;
        }
        let d = self.close(key)?;
        Some(self.answer(d))
    }

    /// Removes decision `key`: releases its prefill and any decode still running.
    fn close(&mut self, key: u64) -> Option<Pending> {
        let d = self.pending.remove(&key)?;
        for run in [&d.fast, &d.slow] {
            if let Decode::Running(id) = run {
                self.seqs.remove(id);
                self.dec.release(*id);
            }
        }
        self.dec.release(d.parked);
        Some(d)
    }

    fn answer(&self, d: Pending) -> Result<HybridOutput, HybridError> {
        let mut timings = d.timings;
        let fast = match d.fast {
            Decode::Done(r) => Some(r.map_err(HybridError::Base)?),
            _ => None,
        };
        timings.decode_fast_ms = fast.as_ref().map(|p| p.timings.decode_ms);
        let (plan, fallback) = match (d.slow, fast) {
            (Decode::Done(Ok(plan)), _) => (plan, None),
            (Decode::Done(Err(e)), Some(fast)) => (fast, Some(fallback_of(&e))),
            (_, Some(fast)) => (fast, None),
            (_, None) => return Err(HybridError::Base(PolicyError::Model("no plan".into()))),
        };
        timings.total_ms = ms(d.t0.elapsed());
        Ok(self.hybrid.finish(&d.routed, plan, fallback, timings))
    }
}
