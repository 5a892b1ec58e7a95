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
//! order: the layer norm's rows (`ops::norm_rows`, gain included), the configured
//! GELU's element function, the same per-row attention (`row_attention::attend_in`), residual adds
//! element by element, and the products as one FMA chain per output ([`rows_times`]),
//! the order in which candle's gemm computes them at the padded row count. That last
//! equality is a property of the gemm kernel on this CPU, not of the code here, so
//! [`RowWeights::verified`] checks it for every product of the network on probe rows
//! before the step is used; a network where any product differs keeps the candle path
//! (and a test checks both paths give the same states and logits bit for bit).

use super::row_attention::attend_in;
use super::row_kv::RowKv;
use super::rows::{agrees_with, attention_scale};
use super::MicroVlaNet;
use crate::model::ops::lanes::{self, Lanes, LanesFn};
use crate::model::ops::{fast_gelu_value, gelu_value, norm_rows, rows_times, Linear};
use candle_core::{Result, Tensor};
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
    /// Token embedding rows `[V, d]` (tied: also the logits' weight, as `tok_t`, k-major
    /// with zero columns up to `vocab_cols`).
    tok: Vec<f32>,
    tok_t: Vec<f32>,
    vocab_cols: usize,
    /// The prefix embeddings k-major: patches `[patch_dim, d]`, history `[F, d]`.
    patch_t: Vec<f32>,
    hist_t: Vec<f32>,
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
        let (Some(patch_t), Some(hist_t)) =
            (checked(&net.patch_embed)?, checked(&net.history_embed)?)
        else {
            return Ok(None);
        };
        let vocab = net.tok_table.dim(0)?;
        if vocab == 0 {
            // No logits to compute (and no rows to pad): the candle path says what is wrong.
            return Ok(None);
        }
        // Zero columns up to whole 16-float vectors: a vocabulary like the serving recipe's
        // 202 (the full demo's 268) otherwise leaves 10 (12) columns of every decode step's
        // logits to the scalar FMA chains of `rows_times`' tail, one dependent chain per
        // output. The real columns' chains, and so their bits, are unchanged; the padding
        // is dropped.
        let vocab_cols = vocab.next_multiple_of(16);
        let tok_t: Vec<f32> = k_major(&net.tok_table)?
            .chunks_exact(vocab)
            .flat_map(|r| {
                r.iter()
                    .copied()
                    .chain(std::iter::repeat_n(0.0, vocab_cols - vocab))
            })
            .collect();
        let w = Self {
            blocks,
            tok: flat(&net.tok_table)?,
            tok_t,
            vocab_cols,
            patch_t,
            hist_t,
            pos: flat(&net.pos_embed)?,
            ln_f: flat(&net.ln_f)?,
            d,
            hidden,
            vocab,
            heads: cfg.n_heads,
            eps: cfg.ln_eps,
            fast_gelu: cfg.fast_gelu,
        };
        let same = agrees_with(
            d,
            |x| net.logits(x),
            |x, out| out.copy_from_slice(&w.logits(x)),
        )?;
        Ok(same.then_some(w))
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

    /// The prompt's input rows `[B, P + T, d]` (row-major): per row its image patches
    /// `patches [B·Pi, patch_dim]` and history `history [B·Hh, F]` embedded as
    /// `MicroVlaNet::embed_prefix` does, then the embeddings of its `T` tokens of `tokens`.
    pub(super) fn embed_prompt(
        &self,
        patches: &[f32],
        history: &[f32],
        tokens: &[u32],
        b: usize,
    ) -> Result<Vec<f32>> {
        let d = self.d;
        let (pd, f) = (self.patch_t.len() / d, self.hist_t.len() / d);
        let mut img = vec![0f32; patches.len() / pd * d];
        kernel(patches, pd, &self.patch_t, d, &mut img);
        let mut hist = vec![0f32; history.len() / f * d];
        kernel(history, f, &self.hist_t, d, &mut hist);
        let toks = self.embed(tokens)?;
        let (pi, ph, t) = (img.len() / b, hist.len() / b, toks.len() / b);
        let mut x = Vec::with_capacity(img.len() + hist.len() + toks.len());
        for i in 0..b {
            x.extend_from_slice(&img[i * pi..(i + 1) * pi]);
            x.extend_from_slice(&hist[i * ph..(i + 1) * ph]);
            x.extend_from_slice(&toks[i * t..(i + 1) * t]);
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
            lanes::dispatch(
                arch,
                Step {
                    w: self,
                    x,
                    pos,
                    rows,
                    per_row,
                    out,
                },
            );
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
        let (rows, v, vc) = (hidden.len() / self.d, self.vocab, self.vocab_cols);
        let mut out = vec![0f32; rows * vc];
        kernel(hidden, self.d, &self.tok_t, vc, &mut out);
        // Drop the padding in place: row r moves down to r·V, never over a row not yet moved.
        for r in 1..rows {
            out.copy_within(r * vc..r * vc + v, r * v);
        }
        out.truncate(rows * v);
        out
    }

    /// `out = layer_norm(x) · gain`, row by row (`ops::norm_rows`).
    #[inline(always)]
    fn norm<L: Lanes>(&self, l: L, x: &[f32], gain: &[f32], out: &mut [f32]) {
        norm_rows(l, x, self.d, self.eps, Some(gain), out);
    }

    /// One block on the new positions' states `h [B·per_row, d]` (updated in place), its
    /// intermediates in `sc` (every element written before it is read).
    #[inline(always)]
    fn block<L: Lanes>(
        &self,
        l: L,
        li: usize,
        h: &mut [f32],
        rows: &mut [&mut RowKv],
        per_row: usize,
        sc: &mut Scratch,
    ) {
        let (d, n) = (self.d, h.len() / self.d);
        let blk = &self.blocks[li];
        let scale = attention_scale(d, self.heads);
        let Scratch {
            a,
            qkv,
            y,
            f,
            attention,
            xt,
        } = sc;
        for (buf, len) in [
            (&mut *a, n * d),
            (&mut *qkv, n * 3 * d),
            (&mut *y, n * d),
            (&mut *f, n * self.hidden),
        ] {
            buf.resize(len, 0.0);
        }
        self.norm(l, h, &blk.ln1, a);
        rows_times(l, a, d, &blk.qkv, 3 * d, qkv, xt);
        for (i, row) in rows.iter_mut().enumerate() {
            let new = &qkv[i * per_row * 3 * d..(i + 1) * per_row * 3 * d];
            for r in new.chunks(3 * d) {
                row.append(li, &r[d..2 * d], &r[2 * d..]);
            }
            let before = row.layer(li, d).t - per_row;
            for (j, r) in new.chunks(3 * d).enumerate() {
                // Position `before + j` attends to itself and every earlier one.
                let seen = row.prefix(li, d, before + j + 1);
                let o = &mut y[(i * per_row + j) * d..(i * per_row + j + 1) * d];
                attend_in(l, &r[..d], seen, self.heads, scale, o, attention);
            }
        }
        rows_times(l, y, d, &blk.proj, d, a, xt);
        add(h, a);
        self.norm(l, h, &blk.ln2, a);
        rows_times(l, a, d, &blk.fc, self.hidden, f, xt);
        // One loop per GELU, not a function pointer: the call inlines and the libm-free
        // one vectorises (an indirect call per element was a fifth of a served decision).
        // (`for` loops, not `for_each`: the loop body stays inside the kernel's SIMD
        // context instead of a generic function compiled without it.)
        if self.fast_gelu {
            for v in f.iter_mut() {
                *v = fast_gelu_value(*v);
            }
        } else {
            for v in f.iter_mut() {
                *v = gelu_value(*v);
            }
        }
        rows_times(l, f, self.hidden, &blk.fc_proj, d, a, xt);
        add(h, a);
    }
}

/// The intermediates of a step's blocks, kept across its layers (and the attention's
/// scores across its rows and positions), and across the steps of a thread ([`SCRATCH`]):
/// every element is written before it is read (allocated once per layer they were some
/// 3 % of a served decision, `perf`, BENCHMARKS.md, session 23).
#[derive(Default)]
struct Scratch {
    a: Vec<f32>,
    qkv: Vec<f32>,
    y: Vec<f32>,
    f: Vec<f32>,
    attention: Vec<f32>,
    /// The products' transposed rows (`ops::rows_times`).
    xt: Vec<f32>,
}

thread_local! {
    /// The row steps' [`Scratch`] of this thread, between its steps.
    static SCRATCH: std::cell::Cell<Scratch> = std::cell::Cell::new(Scratch::default());
}

/// `h += a`, element by element (inlined into the kernel).
#[inline(always)]
fn add(h: &mut [f32], a: &[f32]) {
    for (x, o) in h.iter_mut().zip(a) {
        *x += o;
    }
}

/// The product of [`rows_times`] as a vector kernel (AVX2 registers where the CPU has them).
fn kernel(x: &[f32], k: usize, wt: &[f32], n: usize, out: &mut [f32]) {
    lanes::dispatch(pulp::Arch::new(), Product { x, k, wt, n, out });
}

struct Product<'a> {
    x: &'a [f32],
    k: usize,
    wt: &'a [f32],
    n: usize,
    out: &'a mut [f32],
}

impl LanesFn for Product<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        rows_times(
            l,
            self.x,
            self.k,
            self.wt,
            self.n,
            self.out,
            &mut Vec::new(),
        );
    }
}

/// One [`RowWeights::extend`] of some rows as a vector kernel (see `ops::lanes::LanesFn`
/// for why a struct and not a closure).
struct Step<'a, 'b> {
    w: &'a RowWeights,
    x: &'a [f32],
    pos: &'a [u32],
    rows: &'a mut [&'b mut RowKv],
    per_row: usize,
    out: &'a mut [f32],
}

impl LanesFn for Step<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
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
        // The thread's scratch from its last step (taken: a nested step, of which there is
        // none, would start an empty one): allocated and zero-filled afresh for every
        // step, its buffers were most of a one-row step's allocations (`perf`,
        // BENCHMARKS.md, session 29).
        let mut scratch = SCRATCH.take();
        for li in 0..w.blocks.len() {
            w.block(l, li, &mut h, rows, per_row, &mut scratch);
        }
        SCRATCH.set(scratch);
        for row in rows.iter_mut() {
            row.advance(per_row);
        }
        w.norm(l, &h, &w.ln_f, out);
    }
}

#[cfg(test)]
#[path = "row_step_tests.rs"]
mod tests;
