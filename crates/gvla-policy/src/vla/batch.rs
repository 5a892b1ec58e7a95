//! [`MicroBatch`]: the micro VLA's [`DecodeBatch`] — contexts prefilled and parked under
//! l_b, and fast and slow decodes stepped together on the shared weights, joining and
//! leaving between steps (`decode::step`).
//!
//! The contexts of one `prefill` call are prefilled together, in one batch on per-row
//! caches (`MicroVlaNet::prefill_rows`): each context gets the bits it gets alone, so the
//! governor routes on the same embedding and every decode continues the same row as in a
//! single call. A slow decode of a consensus checkpoint (`vla::consensus`) runs its
//! samples as rows of the same batch and leaves when the last of them is done.

use crate::api::{DecodeBatch, DecodeOptions, Mode, Parked, PolicyError};
use crate::api::{Decoded, SeqId, StageTimings};
use crate::inputs::Prepared;
use crate::model::net::RowKv;
use crate::tokens::tokenizer::{FAST, SLOW};
use crate::vla::consensus::combine;
use crate::vla::decode::{step, Row, RowOut};
use crate::vla::micro_vla::MicroVla;
use gvla_core::Context;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

/// A prefill waiting for its decodes.
struct ParkedRow {
    kv: RowKv,
    item: Arc<Prepared>,
    /// The final state after l_b: the governor's embedding and the fast decode's start.
    embedding: Vec<f32>,
    prefill_ms: f64,
}

/// What a running decode turns into a plan with.
struct RunInfo {
    mode: Mode,
    item: Arc<Prepared>,
    embedding: Vec<f32>,
    prefill_ms: f64,
    started: Instant,
    /// One slot per sample row (consensus), filled as the rows leave.
    rows: Vec<Option<Result<RowOut, PolicyError>>>,
}

/// A running row: the decode it belongs to and its sample index.
type RowKey = (SeqId, usize);

/// The micro VLA's continuous batch.
pub(crate) struct MicroBatch<'a> {
    vla: &'a MicroVla,
    next: SeqId,
    parked: HashMap<SeqId, ParkedRow>,
    running: Vec<(RowKey, Row)>,
    info: HashMap<SeqId, RunInfo>,
}

impl<'a> MicroBatch<'a> {
    pub(crate) fn new(vla: &'a MicroVla) -> Self {
        Self {
            vla,
            next: 0,
            parked: HashMap::new(),
            running: Vec::new(),
            info: HashMap::new(),
        }
    }

    fn id(&mut self) -> SeqId {
        self.next += 1;
        self.next
    }
}

impl DecodeBatch for MicroBatch<'_> {
    fn prefill(&mut self, ctxs: &[&Context]) -> Result<Vec<Parked>, PolicyError> {
        if ctxs.is_empty() {
            return Ok(Vec::new());
        }
        let t = Instant::now();
        let items: Vec<Prepared> = ctxs.iter().map(|c| self.vla.prepare(c)).collect();
        let refs: Vec<&Prepared> = items.iter().collect();
        let (kvs, _, embs, _) = self.vla.prefill_batch(&refs, Mode::Fast)?;
        if kvs.len() != items.len() || embs.len() != items.len() {
            return Err(PolicyError::Model(
                "prefill rows do not match the contexts".into(),
            ));
        }
        let rows = items.into_iter().zip(kvs).zip(embs);
        let prefill_ms = t.elapsed().as_secs_f64() * 1e3;
        let mut out = Vec::with_capacity(ctxs.len());
        for ((item, kv), embedding) in rows {
            let id = self.id();
            out.push(Parked {
                id,
                embedding: embedding.clone(),
                prefill_ms,
            });
            let row = ParkedRow {
                kv,
                item: Arc::new(item),
                embedding,
                prefill_ms,
            };
            self.parked.insert(id, row);
        }
        Ok(out)
    }

    fn start(
        &mut self,
        parked: SeqId,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<SeqId, PolicyError> {
        let (net, tok) = (&self.vla.net, &self.vla.tok);
        let p = self
            .parked
            .get(&parked)
            .ok_or(PolicyError::Input(format!("no parked prefill {parked}")))?;
        let samples = self.vla.meta.consensus.sample_options(mode, opts);
        let k = samples.len();
        let rows: Vec<Row> = samples
            .iter()
            .map(|o| match mode {
                Mode::Fast => {
                    Row::after_instruction(net, tok, p.kv.clone(), p.embedding.clone(), FAST, o)
                }
                Mode::Slow => {
                    let mut kv = p.kv.clone();
                    kv.truncate(self.vla.cfg.prefix_len());
                    Row::before_instruction(net, tok, kv, SLOW, o)
                }
            })
            .collect();
        let info = RunInfo {
            mode,
            item: Arc::clone(&p.item),
            embedding: p.embedding.clone(),
            prefill_ms: p.prefill_ms,
            started: Instant::now(),
            rows: (0..k).map(|_| None).collect(),
        };
        let id = self.id();
        self.info.insert(id, info);
        self.running
            .extend(rows.into_iter().enumerate().map(|(s, row)| ((id, s), row)));
        Ok(id)
    }

    fn step(&mut self) -> Result<Decoded, PolicyError> {
        let steps = self.vla.meta.horizons.future_steps;
        let left = step(&self.vla.net, &self.vla.tok, steps, &mut self.running)?;
        let mut out = Vec::with_capacity(left.len());
        for ((id, s), row) in left {
            let Some(info) = self.info.get_mut(&id) else {
                continue;
            };
            if let Some(slot) = info.rows.get_mut(s) {
                *slot = Some(row);
            }
            if info.rows.iter().any(Option::is_none) {
                continue;
            }
            let Some(info) = self.info.remove(&id) else {
                continue;
            };
            let decode_ms = info.started.elapsed().as_secs_f64() * 1e3;
            let timings = StageTimings::sequential(info.prefill_ms, decode_ms);
            let rows: Vec<Result<RowOut, PolicyError>> = info.rows.into_iter().flatten().collect();
            let plan = match <[_; 1]>::try_from(rows) {
                Ok([row]) => row.and_then(|r| {
                    self.vla
                        .to_plan(&r, &info.item, info.mode, info.embedding, timings)
                }),
                Err(rows) => combine(self.vla, rows, &info.item, &info.embedding, timings),
            };
            out.push((id, plan));
        }
        Ok(out)
    }

    fn release(&mut self, id: SeqId) {
        self.parked.remove(&id);
        self.info.remove(&id);
        self.running.retain(|((k, _), _)| *k != id);
    }

    fn running(&self) -> usize {
        self.running.len()
    }

    fn rows_per_decode(&self, mode: Mode, opts: &DecodeOptions) -> usize {
        self.vla.meta.consensus.rows(mode, opts)
    }
}
