//! [`MicroBatch`]: the micro VLA's [`DecodeBatch`] — contexts prefilled and parked under
//! l_b, and fast and slow decodes stepped together on the shared weights, joining and
//! leaving between steps (`decode::step`).
//!
//! The prefill runs context by context (the single call's own `prefill_batch` of one):
//! candle's batched prefill is not bit-identical to a prefill of one at every shape
//! (measured at the `tiny` preset: terminal embeddings differ in the last bits), and the
//! governor routes on those bits; the decode steps, where the time goes, are batched.

use crate::api::{model_err, DecodeBatch, DecodeOptions, Mode, Parked, PolicyError};
use crate::api::{Decoded, SeqId, StageTimings};
use crate::inputs::Prepared;
use crate::model::net::RowKv;
use crate::tokens::tokenizer::{FAST, SLOW};
use crate::vla::decode::{step, Row};
use crate::vla::micro_vla::MicroVla;
use gvla_core::Context;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

/// A prefill waiting for its decodes.
struct ParkedRow {
    kv: RowKv,
    hidden: Vec<f32>,
    item: Arc<Prepared>,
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
}

/// The micro VLA's continuous batch.
pub(crate) struct MicroBatch<'a> {
    vla: &'a MicroVla,
    next: SeqId,
    parked: HashMap<SeqId, ParkedRow>,
    running: Vec<(SeqId, Row)>,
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
        let mut rows = Vec::with_capacity(ctxs.len());
        for ctx in ctxs {
            let item = self.vla.prepare(ctx);
            let (cache, last, emb, _) = self.vla.prefill_batch(&[&item], Mode::Fast)?;
            let kv = cache.rows().map_err(model_err)?.pop();
            let hidden = last.to_vec2::<f32>().map_err(model_err)?.pop();
            let (Some(kv), Some(hidden), Some(embedding)) = (kv, hidden, emb.into_iter().next())
            else {
                return Err(PolicyError::Model("empty prefill".into()));
            };
            rows.push((item, kv, hidden, embedding));
        }
        let prefill_ms = t.elapsed().as_secs_f64() * 1e3;
        let mut out = Vec::with_capacity(rows.len());
        for (item, kv, hidden, embedding) in rows {
            let id = self.id();
            out.push(Parked {
                id,
                embedding: embedding.clone(),
                prefill_ms,
            });
            let row = ParkedRow {
                kv,
                hidden,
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
        let row = match mode {
            Mode::Fast => {
                Row::after_instruction(net, tok, p.kv.clone(), p.hidden.clone(), FAST, opts)
            }
            Mode::Slow => {
                let mut kv = p.kv.clone();
                kv.truncate(self.vla.cfg.prefix_len());
                Row::before_instruction(net, tok, kv, SLOW, opts)
            }
        };
        let info = RunInfo {
            mode,
            item: Arc::clone(&p.item),
            embedding: p.embedding.clone(),
            prefill_ms: p.prefill_ms,
            started: Instant::now(),
        };
        let id = self.id();
        self.info.insert(id, info);
        self.running.push((id, row));
        Ok(id)
    }

    fn step(&mut self) -> Result<Decoded, PolicyError> {
        let steps = self.vla.meta.horizons.future_steps;
        let left = step(&self.vla.net, &self.vla.tok, steps, &mut self.running)?;
        let mut out = Vec::with_capacity(left.len());
        for (id, row) in left {
            let Some(info) = self.info.remove(&id) else {
                continue;
            };
            let decode_ms = info.started.elapsed().as_secs_f64() * 1e3;
            let timings = StageTimings::sequential(info.prefill_ms, decode_ms);
            let plan = row.and_then(|r| {
                self.vla
                    .to_plan(&r, &info.item, info.mode, info.embedding, timings)
            });
            out.push((id, plan));
        }
        Ok(out)
    }

    fn release(&mut self, id: SeqId) {
        self.parked.remove(&id);
        self.info.remove(&id);
        self.running.retain(|(k, _)| *k != id);
    }

    fn running(&self) -> usize {
        self.running.len()
    }
}
