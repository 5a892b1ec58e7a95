//! Inference steps over independent rows: each row keeps its own keys and values
//! ([`RowKv`], per layer: `row_kv.rs`), so rows of different lengths share one batched
//! step (continuous batching: rows join and leave between steps) and every row's
//! arithmetic is the same whatever else is in the batch. The linear layers run batched
//! (one matmul over the rows); attention runs per row in `row_attention::attend`, with one fixed
//! summation order, so a row decoded alone and the same row decoded among others give
//! bit-identical states.
//!
//! **Why the padding**: the gemm behind candle's CPU matmul computes each output row with
//! the same kernel and summation order once M is large enough, but takes other kernels for
//! small M (measured on this CPU: an output row of an M = 1 product differs in its last
//! bits from the same row inside an M = 64 product for every shape tried; at the `full`
//! preset's shapes M ≥ 3 agree, at the `tiny` preset's M ≥ 12). A step over fewer rows is
//! therefore padded with zero rows to the network's [`MicroVlaNet::min_rows`], so a batch of
//! one runs exactly the arithmetic of a larger batch. That count is measured, not fixed: a
//! fixed 16 (the `tiny` preset's need, rounded up) made every batch-1 decode step of the
//! `full` preset run 16-row products, 1.3× the single-call decode time of the unbatched
//! decoder (BENCHMARKS.md, "Single-call latency of the row decoder").
//!
//! The steps run on plain slices where this CPU allows (`row_step.rs`: the same bits as
//! the candle path here, without its per-op overhead); the candle path below is the
//! reference the slice step is checked against, and the fallback where it is not exact.

use super::row_attention::attend;
use super::row_kv::RowKv;
use super::row_step::RowWeights;
use super::MicroVlaNet;
use crate::model::ops::same_bits;
use candle_core::{Device, Result, Tensor};
use candle_nn::Module;

/// Rows of the reference product of [`MicroVlaNet::min_rows`]: every count from the
/// measured minimum up to this one is checked against it.
const PROBE_ROWS: usize = 64;

/// `x [B, d]` with zero rows appended up to `min` rows.
fn pad_rows(x: Tensor, min: usize) -> Result<Tensor> {
    let (b, d) = x.dims2()?;
    if b >= min {
        return Ok(x);
    }
    let zeros = Tensor::zeros((min - b, d), x.dtype(), x.device())?;
    Tensor::cat(&[&x, &zeros], 0)
}

/// A fixed probe value in [−1, 1) for element `i` (a multiplicative hash: no seed is needed,
/// the probe only has to make different summation orders visible in the last bits).
fn probe_value(i: usize) -> f32 {
    let h = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
    h as f32 / (1u64 << 23) as f32 - 1.0
}

/// Whether `ours` (probe rows in, products out, row-major) gives every bit of candle's
/// product `theirs` on the [`PROBE_ROWS`] probe rows of width `k`.
pub(super) fn agrees_with(
    k: usize,
    theirs: impl Fn(&Tensor) -> Result<Tensor>,
    ours: impl Fn(&[f32], &mut [f32]),
) -> Result<bool> {
    let probe: Vec<f32> = (0..PROBE_ROWS * k).map(probe_value).collect();
    let want: Vec<f32> = theirs(&Tensor::from_vec(
        probe.clone(),
        (PROBE_ROWS, k),
        &Device::Cpu,
    )?)?
    .flatten_all()?
    .to_vec1()?;
    let mut got = vec![0f32; want.len()];
    ours(&probe, &mut got);
    Ok(same_bits(&got, &want))
}

/// The smallest M such that for every M′ in M..=[`PROBE_ROWS`] the product `f` of the first
/// M′ probe rows (width `k`) gives each row the bits it has in the `PROBE_ROWS`-row product.
fn agreeing_rows(k: usize, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<usize> {
    let probe: Vec<f32> = (0..PROBE_ROWS * k).map(probe_value).collect();
    let x = Tensor::from_vec(probe, (PROBE_ROWS, k), &Device::Cpu)?;
    let reference: Vec<Vec<f32>> = f(&x)?.to_vec2()?;
    let mut m = PROBE_ROWS;
    while m > 1 {
        let part: Vec<Vec<f32>> = f(&x.narrow(0, 0, m - 1)?.contiguous()?)?.to_vec2()?;
        let same = part.iter().zip(&reference).all(|(a, b)| same_bits(a, b));
        if !same {
            break;
        }
        m -= 1;
    }
    Ok(m)
}

/// The scale of a row's attention scores, `1/√(d/heads)` rounded once to f32 (one home:
/// the candle path and the step on slices must agree in every bit).
pub(super) fn attention_scale(d: usize, heads: usize) -> f32 {
    (1.0 / ((d / heads) as f64).sqrt()) as f32
}

impl MicroVlaNet {
    /// The fewest rows a step's matmuls run on: the largest [`agreeing_rows`] over the
    /// products of a step (each distinct weight shape of the blocks, and the logits),
    /// measured once per network on this CPU. Decoding pads to it, so every row's
    /// arithmetic is the same at any batch size.
    pub fn min_rows(&self) -> Result<usize> {
        if let Some(&m) = self.min_rows.get() {
            return Ok(m);
        }
        let mut seen: Vec<(usize, usize)> = Vec::new();
        let mut m = agreeing_rows(self.cfg.d_model, |x| self.logits(x))?;
        for blk in &self.blocks {
            for lin in [&blk.qkv, &blk.proj, &blk.fc, &blk.fc_proj] {
                let shape = lin.weight().dims2()?;
                if !seen.contains(&shape) {
                    seen.push(shape);
                    m = m.max(agreeing_rows(shape.1, |x| lin.forward(x))?);
                }
            }
        }
        Ok(*self.min_rows.get_or_init(|| m))
    }

    /// The step on slices (`row_step.rs`), if this network's products agree with candle's
    /// on this CPU; built on first use.
    pub(super) fn row_weights(&self) -> Result<Option<&RowWeights>> {
        if let Some(w) = self.row_weights.get() {
            return Ok(w.as_ref());
        }
        let w = RowWeights::verified(self)?;
        Ok(self.row_weights.get_or_init(|| w).as_ref())
    }

    /// Appends one token per row (`tokens[i]` at position `pos[i]`) to each row's cache
    /// and returns the rows' new final hidden states `[B, d]`. Rows may differ in length.
    pub fn step_rows(
        &self,
        tokens: &[u32],
        pos: &[u32],
        rows: &mut [&mut RowKv],
    ) -> Result<Tensor> {
        let b = tokens.len();
        self.check_rows(b, rows.len(), 1, pos)?;
        let (dev, d) = (&Device::Cpu, self.cfg.d_model);
        match self.row_weights()? {
            Some(w) => Tensor::from_vec(w.extend(&w.embed(tokens)?, pos, rows, 1), (b, d), dev),
            None => {
                let x = self
                    .tok_embed
                    .forward(&Tensor::from_vec(tokens.to_vec(), b, dev)?)?;
                self.step_rows_candle(&x, pos, rows)
            }
        }
    }

    /// Appends input *embeddings* `x [B, T, d]` at `pos [B, T]` (u32) to each row's cache
    /// (T positions per row, in order) and returns their final hidden states `[B, T, d]`:
    /// the bits of T calls of one position each. The latent tier's steps and readout.
    pub fn extend_rows(&self, x: &Tensor, pos: &Tensor, rows: &mut [&mut RowKv]) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let pos_v: Vec<u32> = pos.flatten_all()?.to_vec1()?;
        if pos.dims2()? != (b, t) {
            candle_core::bail!(
                "extend_rows: inputs {:?}, positions {:?}",
                x.dims(),
                pos.dims()
            );
        }
        self.check_rows(b, rows.len(), t, &pos_v)?;
        if let Some(w) = self.row_weights()? {
            let xv: Vec<f32> = x.flatten_all()?.to_vec1()?;
            return Tensor::from_vec(w.extend(&xv, &pos_v, rows, t), (b, t, d), x.device());
        }
        let mut out = Vec::with_capacity(t);
        for j in 0..t {
            let pj: Vec<u32> = (0..b).map(|i| pos_v[i * t + j]).collect();
            let xj = x.narrow(1, j, 1)?.squeeze(1)?.contiguous()?;
            out.push(self.step_rows_candle(&xj, &pj, rows)?);
        }
        Tensor::stack(&out, 1)
    }

    /// `b` inputs (at least one) for `rows` rows, `per_row` positions each, all below
    /// `max_seq`.
    fn check_rows(&self, b: usize, rows: usize, per_row: usize, pos: &[u32]) -> Result<()> {
        if b == 0 || rows != b || pos.len() != b * per_row {
            candle_core::bail!(
                "row step: {b} inputs, {rows} rows, {} positions ({per_row} per row expected)",
                pos.len()
            );
        }
        if let Some(&p) = pos.iter().find(|&&p| p as usize >= self.cfg.max_seq) {
            candle_core::bail!("position {p} exceeds max_seq {}", self.cfg.max_seq);
        }
        Ok(())
    }

    /// One position per row through candle's ops: inputs `x [B, d]` (embeddings) at `pos`
    /// (checked by the caller).
    pub(super) fn step_rows_candle(
        &self,
        x: &Tensor,
        pos: &[u32],
        rows: &mut [&mut RowKv],
    ) -> Result<Tensor> {
        let b = pos.len();
        let dev = &Device::Cpu;
        let d = self.cfg.d_model;
        let nh = self.cfg.n_heads;
        let scale = attention_scale(d, nh);
        let pe = self
            .pos_embed
            .index_select(&Tensor::from_vec(pos.to_vec(), b, dev)?, 0)?;
        let mut h = pad_rows((x + pe)?, self.min_rows()?)?;
        let padded = h.dim(0)?;
        for (li, blk) in self.blocks.iter().enumerate() {
            let a_in = self.norm(&h, &blk.ln1)?;
            let qkv: Vec<f32> = blk.qkv.forward(&a_in)?.flatten_all()?.to_vec1()?;
            let mut y = vec![0f32; padded * d];
            for (i, row) in rows.iter_mut().enumerate() {
                let r = &qkv[i * 3 * d..(i + 1) * 3 * d];
                row.append(li, &r[d..2 * d], &r[2 * d..]);
                attend(
                    &r[..d],
                    row.layer(li, d),
                    nh,
                    scale,
                    &mut y[i * d..(i + 1) * d],
                );
            }
            let y = Tensor::from_vec(y, (padded, d), dev)?;
            h = (h + blk.proj.forward(&y)?)?;
            let m_in = self.norm(&h, &blk.ln2)?;
            h = (h + blk.fc_proj.forward(&self.act(&blk.fc.forward(&m_in)?)?)?)?;
        }
        for row in rows.iter_mut() {
            row.advance(1);
        }
        self.norm(&h.narrow(0, 0, b)?, &self.ln_f)
    }

    /// Logits `[B, V]` of final states `[B, d]`, with the row arithmetic of a batch of
    /// any size (padded to [`MicroVlaNet::min_rows`], see the module doc).
    pub fn row_logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let b = hidden.dim(0)?;
        if let Some(w) = self.row_weights()? {
            let h: Vec<f32> = hidden.flatten_all()?.to_vec1()?;
            return Tensor::from_vec(w.logits(&h), (b, w.vocab), hidden.device());
        }
        self.row_logits_candle(hidden)
    }

    /// [`MicroVlaNet::row_logits`] through candle's matmul.
    pub(super) fn row_logits_candle(&self, hidden: &Tensor) -> Result<Tensor> {
        let b = hidden.dim(0)?;
        self.logits(&pad_rows(hidden.clone(), self.min_rows()?)?)?
            .narrow(0, 0, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::net::ModelConfig;
    use crate::model::params::Params;
    use crate::train::config::TrainConfig;

    /// The hidden state of token 5 at position 0, stepped as a batch of one.
    fn step_alone(net: &MicroVlaNet) -> Vec<f32> {
        let mut kv = RowKv::default();
        let h = net.step_rows(&[5], &[0], &mut [&mut kv]).unwrap();
        h.to_vec2::<f32>().unwrap().remove(0)
    }

    /// At the measured padding, a row stepped alone has every bit it has among 1..=20
    /// other rows (at two presets' shapes: their gemm kernels differ).
    #[test]
    fn a_row_alone_equals_the_row_in_any_batch_at_the_measured_padding() {
        for preset in ["full", "tiny"] {
            let cfg: ModelConfig = TrainConfig::preset(preset).unwrap().model;
            let params = Params::init(&cfg.param_specs(), 3, &Device::Cpu).unwrap();
            let net = MicroVlaNet::new(&cfg, &params).unwrap();
            let m = net.min_rows().unwrap();
            assert!((1..=PROBE_ROWS).contains(&m), "{preset}: min rows {m}");
            let alone = step_alone(&net);
            for b in 2..=21 {
                let mut kvs: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
                let tokens: Vec<u32> = (0..b as u32)
                    .map(|i| if i == 0 { 5 } else { 7 + i })
                    .collect();
                let pos = vec![0u32; b];
                let mut refs: Vec<&mut RowKv> = kvs.iter_mut().collect();
                let h = net.step_rows(&tokens, &pos, &mut refs).unwrap();
                let first = h.to_vec2::<f32>().unwrap().remove(0);
                let same = first
                    .iter()
                    .zip(&alone)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{preset}: row 0 of a batch of {b} differs from the row alone"
                );
            }
        }
    }

    /// `fast_gelu` reaches the row decoder: the same weights step to a hidden state a few
    /// ulps from the exact GELU's, not the same bits.
    #[test]
    fn the_row_decoder_runs_the_configured_gelu() {
        let fast: ModelConfig = TrainConfig::tiny().model;
        assert!(fast.fast_gelu, "new models default to the libm-free GELU");
        let exact = ModelConfig {
            fast_gelu: false,
            ..fast.clone()
        };
        let params = Params::init(&exact.param_specs(), 3, &Device::Cpu).unwrap();
        let step = |cfg: &ModelConfig| step_alone(&MicroVlaNet::new(cfg, &params).unwrap());
        let (a, b) = (step(&exact), step(&fast));
        let max = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(max > 0.0 && max < 1e-4, "max |exact − fast| = {max}");
    }
}
