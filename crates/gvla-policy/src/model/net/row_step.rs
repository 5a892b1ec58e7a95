//! The row decoder's step (`rows.rs`) on plain f32 slices, in one `pulp` kernel per call.
//!
//! Why: at batch 1 a decode step of the candle path is some 45 tensor ops over a few
//! hundred floats each (embedding, per layer two layer norms and gains, four products,
//! the GELU, two residual adds, the final norm), and most of its time is spent allocating
//! their outputs and dispatching them, not computing (BENCHMARKS.md, "Row decoder on
//! slices"). Scoring the withheld region and the closed loop decode one decision at a time
//! by design (their latencies are measured single calls), so that overhead was most of
//! the demo's two longest stages.
//!
//! **Same bits as the candle path.** Every step is the same f32 arithmetic in the same
//! order: the layer norm's row code ([`layer_norm_row`]) then the gain, the configured
//! GELU's element function, the same per-row attention (`rows::attend`), residual adds
//! element by element, and the products as one FMA chain per output ([`rows_times`]),
//! the order in which candle's gemm computes them at the padded row count. That last
//! equality is a property of the gemm kernel on this CPU, not of the code here, so
//! [`RowWeights::verified`] checks it for every product of the network on probe rows
//! before the step is used; a network where any product differs keeps the candle path
//! (and a test checks both paths give the same states and logits bit for bit).

use super::rows::{agrees_with, attend, attention_scale, RowKv};
use super::MicroVlaNet;
use crate::model::ops::{fast_gelu_value, gelu_value, layer_norm_row, rows_times};
use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module};
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

/// One block's weights, products k-major (`[K, N]`).
struct BlockWeights {
    ln1: Vec<f32>,
    qkv: Vec<f32>,
    proj: Vec<f32>,
    ln2: Vec<f32>,
    fc: Vec<f32>,
    fc_proj: Vec<f32>,
}

/// The network's weights as slices for [`MicroVlaNet::step_rows`] (built and checked once
/// per network, on the first step).
pub(super) struct RowWeights {
    blocks: Vec<BlockWeights>,
    /// Token embedding rows `[V, d]` (tied: also the logits' weight, as `tok_t`).
    tok: Vec<f32>,
    tok_t: Vec<f32>,
    pos: Vec<f32>,
    ln_f: Vec<f32>,
    d: usize,
    hidden: usize,
    pub(super) vocab: usize,
    heads: usize,
    eps: f32,
    fast_gelu: bool,
}

/// `t` flattened row-major.
fn flat(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1()
}

/// A weight `[N, K]` as `[K, N]`.
fn k_major(w: &Tensor) -> Result<Vec<f32>> {
    flat(&w.t()?.contiguous()?)
}

/// A linear layer's weight k-major, if [`rows_times`] on it gives candle's bits.
fn checked(lin: &Linear) -> Result<Option<Vec<f32>>> {
    let (n, k) = lin.weight().dims2()?;
    let wt = k_major(lin.weight())?;
    let same = agrees_with(k, |x| lin.forward(x), |x, out| kernel(x, k, &wt, n, out))?;
    Ok(same.then_some(wt))
}

impl RowWeights {
    /// The network's weights, if every product of a step computes on [`rows_times`] the
    /// bits candle's matmul gives on the probe rows (`rows::agrees_with`; module doc);
    /// `None` otherwise.
    pub(super) fn verified(net: &MicroVlaNet) -> Result<Option<Self>> {
        let cfg = &net.cfg;
        let d = cfg.d_model;
        let mut blocks = Vec::with_capacity(net.blocks.len());
        let mut hidden = 0;
        for blk in &net.blocks {
            let (Some(qkv), Some(proj), Some(fc), Some(fc_proj)) = (
                checked(&blk.qkv)?,
                checked(&blk.proj)?,
                checked(&blk.fc)?,
                checked(&blk.fc_proj)?,
            ) else {
                return Ok(None);
            };
            hidden = blk.fc.weight().dim(0)?;
            blocks.push(BlockWeights {
                ln1: flat(&blk.ln1)?,
                qkv,
                proj,
                ln2: flat(&blk.ln2)?,
                fc,
                fc_proj,
            });
        }
        let tok_t = k_major(&net.tok_table)?;
        let vocab = net.tok_table.dim(0)?;
        if !agrees_with(
            d,
            |x| net.logits(x),
            |x, out| kernel(x, d, &tok_t, vocab, out),
        )? {
            return Ok(None);
        }
        Ok(Some(Self {
            blocks,
            tok: flat(&net.tok_table)?,
            tok_t,
            pos: flat(&net.pos_embed)?,
            ln_f: flat(&net.ln_f)?,
            d,
            hidden,
            vocab,
            heads: cfg.n_heads,
            eps: cfg.ln_eps,
            fast_gelu: cfg.fast_gelu,
        }))
    }

    /// Input embedding rows of `tokens` (`[N, d]`, row-major), as the token embedding.
    pub(super) fn embed(&self, tokens: &[u32]) -> Result<Vec<f32>> {
        let d = self.d;
        let mut x = Vec::with_capacity(tokens.len() * d);
        for &t in tokens {
            let t = t as usize;
            if t >= self.vocab {
                candle_core::bail!("token {t} outside the vocabulary of {}", self.vocab);
            }
            x.extend_from_slice(&self.tok[t * d..(t + 1) * d]);
        }
        Ok(x)
    }

    /// Appends `per_row` positions to each row: inputs `x [B·per_row, d]` (embeddings,
    /// row by row) at `pos [B·per_row]`; returns their final hidden states `[B·per_row, d]`.
    /// Each new position attends to the row's earlier ones and itself, so a call with
    /// `per_row` positions gives the bits of `per_row` calls of one. Rows are independent,
    /// so large batches split over threads.
    pub(super) fn extend(
        &self,
        x: &[f32],
        pos: &[u32],
        rows: &mut [&mut RowKv],
        per_row: usize,
    ) -> Vec<f32> {
        let d = self.d;
        let mut out = vec![0f32; x.len()];
        let per = rows.len().div_ceil(rayon::current_num_threads()).max(4);
        let arch = pulp::Arch::new();
        let run = |out: &mut [f32], rows: &mut [&mut RowKv], x: &[f32], pos: &[u32]| {
            arch.dispatch(Step {
                w: self,
                x,
                pos,
                rows,
                per_row,
                out,
            });
        };
        if rows.len() <= per {
            // One chunk: no hop to the pool (a single call's step is tens of microseconds).
            run(&mut out, rows, x, pos);
            return out;
        }
        let n = per * per_row;
        out.par_chunks_mut(n * d)
            .zip(rows.par_chunks_mut(per))
            .zip(x.par_chunks(n * d).zip(pos.par_chunks(n)))
            .for_each(|((out, rows), (x, pos))| run(out, rows, x, pos));
        out
    }

    /// Logits `[B, V]` of final states `[B, d]` (row-major), as [`MicroVlaNet::logits`].
    pub(super) fn logits(&self, hidden: &[f32]) -> Vec<f32> {
        let mut out = vec![0f32; hidden.len() / self.d * self.vocab];
        kernel(hidden, self.d, &self.tok_t, self.vocab, &mut out);
        out
    }

    /// `x ← layer_norm(x) · gain`, row by row, into `out`.
    #[inline(always)]
    fn norm(&self, x: &[f32], gain: &[f32], out: &mut [f32]) {
        for (xr, o) in x.chunks(self.d).zip(out.chunks_mut(self.d)) {
            layer_norm_row(xr, self.eps, o);
            for (v, &g) in o.iter_mut().zip(gain) {
                *v *= g;
            }
        }
    }

    /// One block on the new positions' states `h [B·per_row, d]` (updated in place).
    #[inline(always)]
    fn block(&self, li: usize, h: &mut [f32], rows: &mut [&mut RowKv], per_row: usize) {
        let (d, n) = (self.d, h.len() / self.d);
        let blk = &self.blocks[li];
        let scale = attention_scale(d, self.heads);
        let mut a = vec![0f32; n * d];
        self.norm(h, &blk.ln1, &mut a);
        let mut qkv = vec![0f32; n * 3 * d];
        rows_times(&a, d, &blk.qkv, 3 * d, &mut qkv);
        let mut y = vec![0f32; n * d];
        for (i, row) in rows.iter_mut().enumerate() {
            let new = &qkv[i * per_row * 3 * d..(i + 1) * per_row * 3 * d];
            for r in new.chunks(3 * d) {
                row.append(li, &r[d..2 * d], &r[2 * d..]);
            }
            let (keys, values) = row.layer(li);
            let before = keys.len() / d - per_row;
            for (j, r) in new.chunks(3 * d).enumerate() {
                let seen = (before + j + 1) * d;
                let o = &mut y[(i * per_row + j) * d..(i * per_row + j + 1) * d];
                attend(
                    &r[..d],
                    &keys[..seen],
                    &values[..seen],
                    self.heads,
                    scale,
                    o,
                );
            }
        }
        rows_times(&y, d, &blk.proj, d, &mut a);
        h.iter_mut().zip(&a).for_each(|(x, o)| *x += o);
        self.norm(h, &blk.ln2, &mut a);
        let mut f = vec![0f32; n * self.hidden];
        rows_times(&a, d, &blk.fc, self.hidden, &mut f);
        let act = if self.fast_gelu {
            fast_gelu_value
        } else {
            gelu_value
        };
        f.iter_mut().for_each(|v| *v = act(*v));
        rows_times(&f, self.hidden, &blk.fc_proj, d, &mut a);
        h.iter_mut().zip(&a).for_each(|(x, o)| *x += o);
    }
}

/// The product of [`rows_times`] inside a `pulp` kernel (the lane loops at the CPU's
/// vector width).
fn kernel(x: &[f32], k: usize, wt: &[f32], n: usize, out: &mut [f32]) {
    pulp::Arch::new().dispatch(Product { x, k, wt, n, out });
}

struct Product<'a> {
    x: &'a [f32],
    k: usize,
    wt: &'a [f32],
    n: usize,
    out: &'a mut [f32],
}

impl WithSimd for Product<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        rows_times(self.x, self.k, self.wt, self.n, self.out);
    }
}

/// One [`RowWeights::extend`] of some rows as a `pulp` kernel (see `ops::attention`'s
/// `Forward` for why a struct and not a closure).
struct Step<'a, 'b> {
    w: &'a RowWeights,
    x: &'a [f32],
    pos: &'a [u32],
    rows: &'a mut [&'b mut RowKv],
    per_row: usize,
    out: &'a mut [f32],
}

impl WithSimd for Step<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        let Step {
            w,
            x,
            pos,
            rows,
            per_row,
            out,
        } = self;
        let d = w.d;
        let mut h = x.to_vec();
        for (hr, &p) in h.chunks_mut(d).zip(pos) {
            let p = p as usize * d;
            hr.iter_mut()
                .zip(&w.pos[p..p + d])
                .for_each(|(x, &q)| *x += q);
        }
        for li in 0..w.blocks.len() {
            w.block(li, &mut h, rows, per_row);
        }
        for row in rows.iter_mut() {
            row.advance(per_row);
        }
        w.norm(&h, &w.ln_f, out);
    }
}

#[cfg(test)]
mod tests {
    use crate::model::net::{MicroVlaNet, ModelConfig, RowKv};
    use crate::model::params::Params;
    use crate::train::config::TrainConfig;
    use candle_core::{Device, Tensor};

    fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The step on slices and the candle path give every row the same hidden state and
    /// logits, bit for bit, over several steps of rows of different lengths, at the
    /// presets' shapes and with either GELU. On this project's CPUs the products agree, so
    /// the slice step is on (if a CPU's gemm summed in another order, `row_weights` would be
    /// `None` there and decoding would keep the candle path: correct, only slower).
    #[test]
    fn the_step_on_slices_gives_the_candle_path_bit_for_bit() {
        let wide = ModelConfig {
            d_model: 128,
            n_layers: 4,
            ..TrainConfig::preset("full").unwrap().model
        };
        let exact_gelu = ModelConfig {
            fast_gelu: false,
            ..TrainConfig::tiny().model
        };
        let cfgs = [
            TrainConfig::preset("full").unwrap().model,
            TrainConfig::tiny().model,
            wide,
            exact_gelu,
        ];
        for cfg in cfgs {
            let params = Params::init(&cfg.param_specs(), 11, &Device::Cpu).unwrap();
            let net = MicroVlaNet::new(&cfg, &params).unwrap();
            assert!(
                net.row_weights().unwrap().is_some(),
                "{cfg:?}: products differ"
            );
            let b = 5;
            let mut fast: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
            let mut slow = fast.clone();
            for step in 0..7u32 {
                // Row i joins at step i % 3, so the rows' lengths differ.
                let live: Vec<usize> = (0..b).filter(|&i| step >= (i as u32 % 3)).collect();
                let tokens: Vec<u32> = live
                    .iter()
                    .map(|&i| (i as u32 * 31 + step * 7) % 60)
                    .collect();
                let pos: Vec<u32> = live.iter().map(|&i| fast[i].len() as u32).collect();
                let mut f: Vec<&mut RowKv> = fast
                    .iter_mut()
                    .enumerate()
                    .filter(|(i, _)| live.contains(i))
                    .map(|(_, r)| r)
                    .collect();
                let h_fast = net.step_rows(&tokens, &pos, &mut f).unwrap();
                let mut s: Vec<&mut RowKv> = slow
                    .iter_mut()
                    .enumerate()
                    .filter(|(i, _)| live.contains(i))
                    .map(|(_, r)| r)
                    .collect();
                let x = net
                    .embed_tokens(&Tensor::new(tokens.as_slice(), &Device::Cpu).unwrap())
                    .unwrap();
                let h_slow = net.step_rows_candle(&x, &pos, &mut s).unwrap();
                assert_eq!(bits(&h_fast), bits(&h_slow), "{cfg:?} step {step}: states");
                let l_fast = net.row_logits(&h_fast).unwrap();
                let l_slow = net.row_logits_candle(&h_slow).unwrap();
                assert_eq!(bits(&l_fast), bits(&l_slow), "{cfg:?} step {step}: logits");
            }
        }
    }

    /// Several positions per row in one `extend_rows` give the bits of that many single
    /// steps (on slices and through candle), and continue the rows as they would.
    #[test]
    fn extending_by_several_positions_equals_single_steps() {
        let cfg = TrainConfig::preset("full").unwrap().model;
        let params = Params::init(&cfg.param_specs(), 5, &Device::Cpu).unwrap();
        let net = MicroVlaNet::new(&cfg, &params).unwrap();
        let (b, t, d) = (3, 4, cfg.d_model);
        let prompt: Vec<u32> = (0..b as u32).map(|i| 3 + i).collect();
        let mut one: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
        let mut refs: Vec<&mut RowKv> = one.iter_mut().collect();
        net.step_rows(&prompt, &[0, 0, 0], &mut refs).unwrap();
        let (mut many, mut candle) = (one.clone(), one.clone());
        let x = Tensor::randn(0f32, 1.0, (b, t, d), &Device::Cpu).unwrap();
        let pos: Vec<u32> = (0..b * t).map(|i| 1 + (i % t) as u32).collect();
        let pos_t = Tensor::from_vec(pos.clone(), (b, t), &Device::Cpu).unwrap();
        let mut refs: Vec<&mut RowKv> = many.iter_mut().collect();
        let all = net.extend_rows(&x, &pos_t, &mut refs).unwrap();
        for j in 0..t {
            let xj = x
                .narrow(1, j, 1)
                .unwrap()
                .squeeze(1)
                .unwrap()
                .contiguous()
                .unwrap();
            let pj: Vec<u32> = (0..b).map(|i| pos[i * t + j]).collect();
            let mut r1: Vec<&mut RowKv> = one.iter_mut().collect();
            let mut r2: Vec<&mut RowKv> = candle.iter_mut().collect();
            let fast = net
                .extend_rows(
                    &xj.unsqueeze(1).unwrap(),
                    &Tensor::from_vec(pj.clone(), (b, 1), &Device::Cpu).unwrap(),
                    &mut r1,
                )
                .unwrap();
            let slow = net.step_rows_candle(&xj, &pj, &mut r2).unwrap();
            let want = bits(&all.narrow(1, j, 1).unwrap().squeeze(1).unwrap());
            assert_eq!(
                bits(&fast.squeeze(1).unwrap()),
                want,
                "position {j}: one at a time"
            );
            assert_eq!(bits(&slow), want, "position {j}: candle");
        }
        assert!(many
            .iter()
            .zip(&one)
            .all(|(a, b)| a.len() == b.len() && a.len() == 1 + t));
        let mut r: Vec<&mut RowKv> = many.iter_mut().collect();
        let err = net
            .extend_rows(&x, &pos_t.narrow(0, 0, 2).unwrap(), &mut r)
            .unwrap_err();
        assert!(err.to_string().contains("positions"), "{err}");
    }

    /// A token outside the vocabulary is an error of the step, not a panic.
    #[test]
    fn a_token_outside_the_vocabulary_is_an_error() {
        let cfg = TrainConfig::tiny().model;
        let params = Params::init(&cfg.param_specs(), 1, &Device::Cpu).unwrap();
        let net = MicroVlaNet::new(&cfg, &params).unwrap();
        let mut kv = RowKv::default();
        let err = net
            .step_rows(&[cfg.vocab_size as u32], &[0], &mut [&mut kv])
            .unwrap_err();
        assert!(err.to_string().contains("vocabulary"), "{err}");
    }
}
