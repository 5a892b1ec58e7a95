//! A context prefilled under l_b with its cache ([`crate::Prefilled`] of the micro VLA):
//! the hybrid's path — the governor reads the embedding, then one decode continues the
//! same cache, fast or slow (the slow one as the consensus of `vla::consensus`).

use crate::api::{DecodeOptions, Mode, PlanOutput, PolicyError, Prefilled, StageTimings};
use crate::inputs::Prepared;
use crate::model::net::RowKv;
use crate::tokens::tokenizer::SLOW;
use crate::vla::decode::{decode_rows, run_rows, Phase, Row};
use crate::vla::micro_vla::MicroVla;
use candle_core::Tensor;
use gvla_core::Context;
use std::time::Instant;

/// A context prefilled under l_b with its cache (one row). The latent tier wraps it
/// (same prefill, same governor embedding) and continues from its cache.
pub(crate) struct MicroPrefilled<'a> {
    pub(crate) vla: &'a MicroVla,
    pub(crate) item: Prepared,
    pub(crate) cache: RowKv,
    pub(crate) last: Tensor,
    pub(crate) embedding: Vec<f32>,
    pub(crate) prefill_ms: f64,
}

impl MicroVla {
    /// Prefills one context under l_b (the [`Policy::prefill`] of this policy, unboxed).
    pub(crate) fn prefill_one(&self, ctx: &Context) -> Result<MicroPrefilled<'_>, PolicyError> {
        let t = Instant::now();
        let item = self.prepare(ctx);
        let (cache, last, emb, _) = self.prefill_batch(&[&item], Mode::Fast)?;
        let (Some(cache), Some(embedding)) = (cache.into_iter().next(), emb.into_iter().next())
        else {
            return Err(PolicyError::Model("empty prefill".into()));
        };
        Ok(MicroPrefilled {
            vla: self,
            item,
            cache,
            last,
            embedding,
            prefill_ms: t.elapsed().as_secs_f64() * 1e3,
        })
    }
}

impl Prefilled for MicroPrefilled<'_> {
    fn embedding(&self) -> &[f32] {
        &self.embedding
    }

    fn prefill_ms(&self) -> f64 {
        self.prefill_ms
    }

    fn decode_fast(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        let t = Instant::now();
        let rows = decode_rows(
            &self.vla.net,
            &self.vla.tok,
            vec![self.cache.clone()],
            self.last.clone(),
            Phase::Action,
            self.vla.meta.horizons.future_steps,
            opts,
        )?;
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let timings = StageTimings::sequential(self.prefill_ms, decode_ms);
        let row = rows
            .first()
            .ok_or(PolicyError::Model("empty decode".into()))?;
        self.vla
            .to_plan(row, &self.item, Mode::Fast, self.embedding.clone(), timings)
    }

    /// Reuses the cached image+history prefix: l_s replaces l_b after it and decoding
    /// starts there (the l_s step is the first decode step); the cache itself is kept, so
    /// a fast decode afterwards is still exact.
    fn decode_slow(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        let t = Instant::now();
        let vla = self.vla;
        let mut kv = self.cache.clone();
        kv.truncate(vla.cfg.prefix_len());
        let rows = vla
            .meta
            .consensus
            .sample_options(Mode::Slow, opts)
            .iter()
            .enumerate()
            .map(|(s, o)| {
                (
                    s,
                    Row::before_instruction(&vla.net, &vla.tok, kv.clone(), SLOW, o),
                )
            })
            .collect();
        let steps = vla.meta.horizons.future_steps;
        let rows = run_rows(&vla.net, &vla.tok, steps, rows)?;
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let timings = StageTimings::sequential(self.prefill_ms, decode_ms);
        vla.answer(
            &rows,
            &self.item,
            Mode::Slow,
            self.embedding.clone(),
            timings,
        )
    }
}
