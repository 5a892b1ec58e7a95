//! Inference steps over independent rows: each row keeps its own keys and values
//! ([`RowKv`], token-major, per layer), so rows of different lengths share one batched
//! step (continuous batching: rows join and leave between steps) and every row's
//! arithmetic is the same whatever else is in the batch. The linear layers run batched
//! (one matmul over the rows); attention runs per row in [`attend`], with one fixed
//! summation order, so a row decoded alone and the same row decoded among others give
//! bit-identical states.
//!
//! **Why the padding to [`MIN_ROWS`]**: the gemm behind candle's CPU matmul computes each
//! output row with the same kernel and summation order once M is large enough, but takes
//! other kernels for small M (measured on this CPU: an output row of an M = 1 product
//! differs in its last bits from the same row inside an M = 64 product for every shape
//! tried; at the `full` preset's shapes M ≥ 3 agree, at the `tiny` preset's M ≥ 12). A
//! step over fewer rows is therefore padded with zero rows to `MIN_ROWS`, so a batch of
//! one runs exactly the arithmetic of a batch of sixteen.

use super::{KvCache, MicroVlaNet};
use crate::model::ops::gelu;
use candle_core::{Device, Result, Tensor};
use candle_nn::Module;

/// One row's keys and values per layer, `[T, d]` token-major (heads side by side, as
/// the qkv projection writes them).
#[derive(Debug, Clone, Default)]
pub struct RowKv {
    layers: Vec<(Vec<f32>, Vec<f32>)>,
    len: usize,
}

impl RowKv {
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Drops every position from `len` on (e.g. the fast instruction before l_s).
    pub fn truncate(&mut self, len: usize) {
        if len >= self.len {
            return;
        }
        let d = self.layers.first().map_or(0, |(k, _)| k.len() / self.len);
        for (k, v) in &mut self.layers {
            k.truncate(len * d);
            v.truncate(len * d);
        }
        self.len = len;
    }
}

impl KvCache {
    /// The cache of a batch `[B, heads, T, d_head]` as one [`RowKv`] per row.
    pub fn rows(&self) -> Result<Vec<RowKv>> {
        let Some((k0, _)) = self.layers.first() else {
            return Ok(Vec::new());
        };
        let (b, nh, t, dh) = k0.dims4()?;
        let mut rows: Vec<RowKv> = (0..b)
            .map(|_| RowKv {
                layers: Vec::with_capacity(self.layers.len()),
                len: t,
            })
            .collect();
        for (k, v) in &self.layers {
            // [B, h, T, dh] -> [B, T, h, dh]: token-major rows.
            let k: Vec<f32> = k.transpose(1, 2)?.flatten_all()?.to_vec1()?;
            let v: Vec<f32> = v.transpose(1, 2)?.flatten_all()?.to_vec1()?;
            let n = t * nh * dh;
            for (i, row) in rows.iter_mut().enumerate() {
                row.layers.push((
                    k[i * n..(i + 1) * n].to_vec(),
                    v[i * n..(i + 1) * n].to_vec(),
                ));
            }
        }
        Ok(rows)
    }
}

/// The fewest rows a batched matmul of a step runs on (see the module doc).
pub const MIN_ROWS: usize = 16;

/// `x [B, d]` with zero rows appended up to [`MIN_ROWS`].
fn pad_rows(x: Tensor) -> Result<Tensor> {
    let (b, d) = x.dims2()?;
    if b >= MIN_ROWS {
        return Ok(x);
    }
    let zeros = Tensor::zeros((MIN_ROWS - b, d), x.dtype(), x.device())?;
    Tensor::cat(&[&x, &zeros], 0)
}

/// Lanes of the fixed-order dot product (a multiple of every SIMD width in use).
const LANES: usize = 8;

/// `Σ a_i b_i` in a fixed order: `LANES` interleaved partial sums, then their sum left to
/// right, then the tail. Depends only on the two slices.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut ca = a.chunks_exact(LANES);
    let mut cb = b.chunks_exact(LANES);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s += x * y;
    }
    s
}

/// Causal attention of one query `q [d]` over a row's keys and values `[T, d]` (all of
/// them: the query is the last token), head by head, into `out [d]`. The softmax is the
/// one of `ops::softmax_last_dim` (max, exp, sequential sum, scale by the inverse).
fn attend(q: &[f32], keys: &[f32], values: &[f32], nh: usize, scale: f32, out: &mut [f32]) {
    let d = q.len();
    let dh = d / nh;
    let t = keys.len() / d;
    let mut p = vec![0f32; t];
    for h in 0..nh {
        let qh = &q[h * dh..(h + 1) * dh];
        for (j, pj) in p.iter_mut().enumerate() {
            *pj = dot(qh, &keys[j * d + h * dh..j * d + (h + 1) * dh]) * scale;
        }
        let m = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for pj in p.iter_mut() {
            *pj = (*pj - m).exp();
            sum += *pj;
        }
        let inv = 1.0 / sum;
        let oh = &mut out[h * dh..(h + 1) * dh];
        oh.fill(0.0);
        for (j, pj) in p.iter().enumerate() {
            let w = pj * inv;
            for (o, &v) in oh
                .iter_mut()
                .zip(&values[j * d + h * dh..j * d + (h + 1) * dh])
            {
                *o += w * v;
            }
        }
    }
}

impl MicroVlaNet {
    /// Appends one token per row (`tokens[i]` at position `pos[i]`) to each row's cache
    /// and returns the rows' new final hidden states `[B, d]`. Rows may differ in length.
    pub fn step_rows(
        &self,
        tokens: &[u32],
        pos: &[u32],
        rows: &mut [&mut RowKv],
    ) -> Result<Tensor> {
        let b = tokens.len();
        if pos.len() != b || rows.len() != b || b == 0 {
            candle_core::bail!(
                "step_rows: {b} tokens, {} positions, {} rows",
                pos.len(),
                rows.len()
            );
        }
        if let Some(&p) = pos.iter().find(|&&p| p as usize >= self.cfg.max_seq) {
            candle_core::bail!("position {p} exceeds max_seq {}", self.cfg.max_seq);
        }
        let dev = &Device::Cpu;
        let d = self.cfg.d_model;
        let nh = self.cfg.n_heads;
        let scale = (1.0 / ((d / nh) as f64).sqrt()) as f32;
        let x = self
            .tok_embed
            .forward(&Tensor::from_vec(tokens.to_vec(), b, dev)?)?;
        let pe = self
            .pos_embed
            .index_select(&Tensor::from_vec(pos.to_vec(), b, dev)?, 0)?;
        let mut h = pad_rows((x + pe)?)?;
        let padded = h.dim(0)?;
        for (li, blk) in self.blocks.iter().enumerate() {
            let a_in = self.norm(&h, &blk.ln1)?;
            let qkv: Vec<f32> = blk.qkv.forward(&a_in)?.flatten_all()?.to_vec1()?;
            let mut y = vec![0f32; padded * d];
            for (i, row) in rows.iter_mut().enumerate() {
                let r = &qkv[i * 3 * d..(i + 1) * 3 * d];
                if row.layers.len() <= li {
                    row.layers.push((Vec::new(), Vec::new()));
                }
                let (k, v) = &mut row.layers[li];
                k.extend_from_slice(&r[d..2 * d]);
                v.extend_from_slice(&r[2 * d..]);
                attend(&r[..d], k, v, nh, scale, &mut y[i * d..(i + 1) * d]);
            }
            let y = Tensor::from_vec(y, (padded, d), dev)?;
            h = (h + blk.proj.forward(&y)?)?;
            let m_in = self.norm(&h, &blk.ln2)?;
            h = (h + blk.fc_proj.forward(&gelu(&blk.fc.forward(&m_in)?)?)?)?;
        }
        for row in rows.iter_mut() {
            row.len += 1;
        }
        self.norm(&h.narrow(0, 0, b)?, &self.ln_f)
    }

    /// Logits `[B, V]` of final states `[B, d]`, with the row arithmetic of a batch of
    /// any size (padded to [`MIN_ROWS`], see the module doc).
    pub fn row_logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let b = hidden.dim(0)?;
        self.logits(&pad_rows(hidden.clone())?)?.narrow(0, 0, b)
    }
}
