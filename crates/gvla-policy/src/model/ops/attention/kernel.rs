//! The loops of the fused attention, for blocks of `R` query rows at once.
//!
//! Why blocks: one query row at a time, each key row of kᵀ or vᵀ is loaded (and each score
//! row loaded and stored) once per head dimension for a single multiply-add per element, so
//! the loops wait on memory, not on the vector unit (the attention was a quarter of a
//! training step at sequence 160, BENCHMARKS.md). A block of [`BLOCK`] rows loads each key
//! row once for `BLOCK` rows, their partial scores held in registers.
//!
//! **Explicit vectors** (`ops::lanes`): written over `[f32; 8]` arrays and left to LLVM,
//! these loops reloaded their slice pointers from the stack on every step and, where a loop
//! over whole lanes looked countable, were vectorised across its iterations — eight scalar
//! loads gathered into each vector (BENCHMARKS.md, session 18: 1.25–1.3× the training step
//! at sequence 160 together with the other changes there). A block's scores live
//! chunk-major ([`Blk`]: keys `8m..8m + 8` of all `R` rows, then the next 8 keys), so a loop
//! over keys walks one pointer through the block and one through a key row; products over
//! the head dimension run two columns at a time, loading the block's probabilities once for
//! both.
//!
//! **The same bits as one row at a time**: every output element is computed with the same
//! f32 operations in the same order — a score from 0 adding the head dimensions in order,
//! a dot product in 8 interleaved lanes summed in lane order, a key gradient adding the
//! rows in order. Blocks start at multiples of [`BLOCK`] (a divisor of [`LANES`]), so the
//! rows of a block share their padded key count; the last `T mod BLOCK` rows run as blocks
//! of one. A test runs every row as a block of one and compares every bit.

use super::{padded, Dims, Head, LANES};
use crate::model::ops::lanes::{self, Lane, Lanes};

/// Query rows per block.
pub(super) const BLOCK: usize = 4;
const _: () = assert!(LANES.is_multiple_of(BLOCK));

/// A block's scores (or probabilities, or their gradients) over its `np` keys,
/// chunk-major: entry `m·R + r` holds keys `8m..8m + 8` of the block's row `r`.
type Blk = [Lane];

/// Row `c` of a transposed `[dh][tp]` matrix as whole lanes.
#[inline(always)]
fn key_lanes(m: &[f32], tp: usize, c: usize) -> &[Lane] {
    m[c * tp..(c + 1) * tp].as_chunks::<LANES>().0
}

/// `out[r] = Σ_c a[c][r] · m[c][..]` for the block's `R` rows, `a` transposed (`[dh][R]`)
/// and `m [dh][tp]`; `out` chunk-major over `out.len() / R` chunks. Each sum starts at 0
/// and adds the head dimensions in order.
#[inline(always)]
fn rows_times_t<L: Lanes, const R: usize>(
    l: L,
    a: &[[f32; R]],
    m: &[f32],
    tp: usize,
    out: &mut Blk,
) {
    for (j, outm) in out.chunks_exact_mut(R).enumerate() {
        let mut acc = [l.splat(0.0); R];
        for (row, ac) in m.chunks_exact(tp).zip(a) {
            let Some(mv) = row.as_chunks::<LANES>().0.get(j) else {
                return;
            };
            let mv = l.load(mv);
            for (acc, &s) in acc.iter_mut().zip(ac) {
                *acc = l.mul_acc(*acc, l.splat(s), mv);
            }
        }
        for (o, acc) in outm.iter_mut().zip(acc) {
            *o = l.array(acc);
        }
    }
}

/// Dot products of the block's rows with key rows `c` and `c + 1` of `k [dh][tp]`
/// (`lanes::dot`'s lanes and order for each), over the block's chunks.
#[inline(always)]
fn dots2<L: Lanes, const R: usize>(l: L, p: &Blk, k: &[f32], tp: usize, c: usize) -> [[f32; R]; 2] {
    let (k0, k1) = (key_lanes(k, tp, c), key_lanes(k, tp, c + 1));
    let mut acc = [[l.splat(0.0); R]; 2];
    for ((pm, a), b) in p.chunks_exact(R).zip(k0).zip(k1) {
        let (a, b) = (l.load(a), l.load(b));
        for (r, pv) in pm.iter().enumerate() {
            let pv = l.load(pv);
            acc[0][r] = l.mul_acc(acc[0][r], pv, a);
            acc[1][r] = l.mul_acc(acc[1][r], pv, b);
        }
    }
    acc.map(|rows| rows.map(|a| l.array(a).into_iter().sum::<f32>()))
}

/// One column's [`dots2`] (an odd head width's last column).
#[inline(always)]
fn dots1<L: Lanes, const R: usize>(l: L, p: &Blk, k: &[f32], tp: usize, c: usize) -> [f32; R] {
    let mut acc = [l.splat(0.0); R];
    for (pm, a) in p.chunks_exact(R).zip(key_lanes(k, tp, c)) {
        let a = l.load(a);
        for (acc, pv) in acc.iter_mut().zip(pm) {
            *acc = l.mul_acc(*acc, l.load(pv), a);
        }
    }
    acc.map(|a| l.array(a).into_iter().sum::<f32>())
}

/// `y[c] += Σ_r coef[r] · x[r]` over the block's chunks of key row `c` of `y [dh][tp]`,
/// the rows added in order.
#[inline(always)]
fn axpy_rows<L: Lanes, const R: usize>(
    l: L,
    y: &mut [f32],
    tp: usize,
    c: usize,
    coef: [f32; R],
    x: &Blk,
) {
    let yc = y[c * tp..(c + 1) * tp].as_chunks_mut::<LANES>().0;
    let coef = coef.map(|a| l.splat(a));
    for (yv, xm) in yc.iter_mut().zip(x.chunks_exact(R)) {
        let mut acc = l.load(yv);
        for (&a, xv) in coef.iter().zip(xm) {
            acc = l.mul_acc(acc, a, l.load(xv));
        }
        *yv = l.array(acc);
    }
}

/// Row `r` of the block ← its softmax at `scale` over keys `j < n`, exactly 0 from key `n`
/// on (so the padding adds nothing wherever it multiplies). The order of [`lanes`] on the
/// row's first `n` keys (max) and on all its keys (sum).
#[inline(always)]
fn softmax_row<L: Lanes, const R: usize>(l: L, p: &mut Blk, r: usize, n: usize, scale: f32) {
    let (full, rest) = (n / LANES, n % LANES);
    let mut acc = l.splat(f32::NEG_INFINITY);
    for pm in p.chunks_exact(R).take(full) {
        acc = l.max(acc, l.load(&pm[r]));
    }
    let mut m = l.array(acc).into_iter().fold(f32::NEG_INFINITY, f32::max);
    if rest > 0 {
        if let Some(pm) = p.chunks_exact(R).nth(full) {
            m = pm[r][..rest].iter().fold(m, |a, &v| a.max(v));
        }
    }
    let (mv, sv) = (l.splat(m), l.splat(scale));
    let mut sum = l.splat(0.0);
    for (j, pm) in p.chunks_exact_mut(R).enumerate() {
        // Exponentials of every key, then the causal mask: keys from `n` on are 0.
        let mut e = l.array(l.exp(l.mul(l.sub(l.load(&pm[r]), mv), sv)));
        if (j + 1) * LANES > n {
            e.iter_mut()
                .skip(n.saturating_sub(j * LANES))
                .for_each(|v| *v = 0.0);
        }
        pm[r] = e;
        sum = l.add(sum, l.load(&e));
    }
    let inv = l.splat(1.0 / l.array(sum).into_iter().fold(0.0, |a, b| a + b));
    for pm in p.chunks_exact_mut(R) {
        pm[r] = l.array(l.mul(l.load(&pm[r]), inv));
    }
}

/// The block's `R` query rows from `i0` ← the softmax over keys `j ≤ i` of `scale · q_i ·
/// k_j`, chunk-major into `p`, with `qt` the rows' q transposed. Returns the block's padded
/// key count.
#[inline(always)]
fn probs<L: Lanes, const R: usize>(
    l: L,
    hd: &Head,
    dm: &Dims,
    i0: usize,
    qt: &mut [f32],
    p: &mut [Lane],
) -> usize {
    let np = padded(i0 + R);
    debug_assert!(R == 1 || (i0.is_multiple_of(R) && padded(i0 + 1) == np));
    let qt = transpose_rows::<R>(&hd.q[i0 * dm.dh..(i0 + R) * dm.dh], dm.dh, dm.dh, qt);
    let p = &mut p[..np / LANES * R];
    rows_times_t::<L, R>(l, qt, &hd.kt, dm.tp, p);
    for r in 0..R {
        softmax_row::<L, R>(l, p, r, i0 + r + 1, dm.scale);
    }
    np
}

/// The rows of `0..t` that run in [`BLOCK`]-row blocks (the rest run as blocks of one);
/// none where `blocked` is false (the test's reference).
#[inline(always)]
fn whole_blocks(t: usize, blocked: bool) -> usize {
    if blocked {
        t - t % BLOCK
    } else {
        0
    }
}

/// A head's forward scratch: the block's probabilities and its q transposed.
struct FwdScratch {
    p: Vec<Lane>,
    qt: Vec<f32>,
}

/// Forward of rows `i0..i0 + R` of head `h`: `y [T, d]`.
#[inline(always)]
fn forward_rows<L: Lanes, const R: usize>(
    l: L,
    hd: &Head,
    dm: &Dims,
    h: usize,
    i0: usize,
    s: &mut FwdScratch,
    y: &mut [f32],
) {
    let (d, dh, tp) = (dm.d, dm.dh, dm.tp);
    let np = probs::<L, R>(l, hd, dm, i0, &mut s.qt, &mut s.p);
    let p = &s.p[..np / LANES * R];
    let mut put = |c: usize, o: [f32; R]| {
        for (r, &v) in o.iter().enumerate() {
            y[(i0 + r) * d + h * dh + c] = v;
        }
    };
    for c in (0..dh - dh % 2).step_by(2) {
        let [a, b] = dots2::<L, R>(l, p, &hd.vt, tp, c);
        put(c, a);
        put(c + 1, b);
    }
    if dh % 2 == 1 {
        put(dh - 1, dots1::<L, R>(l, p, &hd.vt, tp, dh - 1));
    }
}

/// Forward for one batch element: `x [T, 3d]` → `y [T, d]`.
#[inline(always)]
pub(super) fn forward_one<L: Lanes>(l: L, x: &[f32], y: &mut [f32], dm: &Dims, blocked: bool) {
    let mut hd = Head::new(dm);
    let mut s = FwdScratch {
        p: vec![[0.0; LANES]; dm.tp / LANES * BLOCK],
        qt: vec![0.0; dm.dh * BLOCK],
    };
    for h in 0..dm.heads {
        hd.load(x, dm, h);
        let whole = whole_blocks(dm.t, blocked);
        for i in (0..whole).step_by(BLOCK) {
            forward_rows::<L, BLOCK>(l, &hd, dm, h, i, &mut s, y);
        }
        for i in whole..dm.t {
            forward_rows::<L, 1>(l, &hd, dm, h, i, &mut s, y);
        }
    }
}

/// A head's backward scratch: probabilities and score gradients of a block (chunk-major),
/// the block's q and upstream gradients transposed (`[dh][R]`), dq `[T][dh]`, dkᵀ and dvᵀ
/// `[dh][tp]`.
struct Grads {
    p: Vec<Lane>,
    ds: Vec<Lane>,
    qt: Vec<f32>,
    gt: Vec<f32>,
    dq: Vec<f32>,
    dkt: Vec<f32>,
    dvt: Vec<f32>,
}

/// Backward of rows `i0..i0 + R` of head `h`: dq rows, and their terms of dk and dv.
#[inline(always)]
fn backward_rows<L: Lanes, const R: usize>(
    l: L,
    hd: &Head,
    dm: &Dims,
    h: usize,
    i0: usize,
    yg: (&[f32], &[f32]),
    s: &mut Grads,
) {
    let (y, g) = yg;
    let (tp, d, dh) = (dm.tp, dm.d, dm.dh);
    let np = probs::<L, R>(l, hd, dm, i0, &mut s.qt, &mut s.p);
    let n = np / LANES * R;
    let mut gy = [0.0f32; R];
    let rows = (i0 * d + h * dh)..((i0 + R - 1) * d + (h + 1) * dh);
    let gb = &g[rows.clone()];
    for (r, gy) in gy.iter_mut().enumerate() {
        let row = r * d..r * d + dh;
        // Σ_j p_ij · dp_ij = g_i · y_i (y_i = Σ_j p_ij v_j).
        *gy = lanes::dot(
            l,
            &gb[row.clone()],
            &y[rows.start + row.start..rows.start + row.end],
        );
    }
    let gt = transpose_rows::<R>(gb, d, dh, &mut s.gt);
    let ds = &mut s.ds[..n];
    rows_times_t::<L, R>(l, gt, &hd.vt, tp, ds);
    let (gy, sc) = (gy.map(|v| l.splat(v)), l.splat(dm.scale));
    for (dm_, pm) in ds.chunks_exact_mut(R).zip(s.p[..n].chunks_exact(R)) {
        for ((dr, pr), &gy) in dm_.iter_mut().zip(pm).zip(&gy) {
            // p · (dp − g·y) · scale, in that order.
            *dr = l.array(l.mul(l.mul(l.load(pr), l.sub(l.load(dr), gy)), sc));
        }
    }
    let (ds, p) = (&s.ds[..n], &s.p[..n]);
    let qt = s.qt[..dh * R].as_chunks::<R>().0;
    for c in (0..dh - dh % 2).step_by(2) {
        let o = dots2::<L, R>(l, ds, &hd.kt, tp, c);
        for (k, o) in o.iter().enumerate() {
            for (r, &v) in o.iter().enumerate() {
                s.dq[(i0 + r) * dh + c + k] = v;
            }
        }
    }
    if dh % 2 == 1 {
        let o = dots1::<L, R>(l, ds, &hd.kt, tp, dh - 1);
        for (r, &v) in o.iter().enumerate() {
            s.dq[(i0 + r) * dh + dh - 1] = v;
        }
    }
    for (c, (gc, qc)) in gt.iter().zip(qt).enumerate() {
        axpy_rows::<L, R>(l, &mut s.dvt, tp, c, *gc, p);
        axpy_rows::<L, R>(l, &mut s.dkt, tp, c, *qc, ds);
    }
}

/// `R` rows of `dh` floats, `stride` apart in `a`, transposed into `[dh][R]` in `out`.
#[inline(always)]
fn transpose_rows<'a, const R: usize>(
    a: &[f32],
    stride: usize,
    dh: usize,
    out: &'a mut [f32],
) -> &'a [[f32; R]] {
    let at = out[..dh * R].as_chunks_mut::<R>().0;
    for (c, col) in at.iter_mut().enumerate() {
        for (r, v) in col.iter_mut().enumerate() {
            *v = a[r * stride + c];
        }
    }
    at
}

/// Backward for one batch element: `dx [T, 3d]` from the input `x`, the output `y` and its
/// gradient `g` (both `[T, d]`). dq row by row; dk and dv accumulate transposed, along keys.
#[inline(always)]
pub(super) fn backward_one<L: Lanes>(
    l: L,
    x: &[f32],
    y: &[f32],
    g: &[f32],
    dx: &mut [f32],
    dm: &Dims,
    blocked: bool,
) {
    let (t, tp, d, dh) = (dm.t, dm.tp, dm.d, dm.dh);
    let mut hd = Head::new(dm);
    let mut s = Grads {
        p: vec![[0.0; LANES]; tp / LANES * BLOCK],
        ds: vec![[0.0; LANES]; tp / LANES * BLOCK],
        qt: vec![0.0; BLOCK * dh],
        gt: vec![0.0; BLOCK * dh],
        dq: vec![0.0; t * dh],
        dkt: vec![0.0; tp * dh],
        dvt: vec![0.0; tp * dh],
    };
    for h in 0..dm.heads {
        hd.load(x, dm, h);
        s.dkt.fill(0.0);
        s.dvt.fill(0.0);
        let whole = whole_blocks(t, blocked);
        for i in (0..whole).step_by(BLOCK) {
            backward_rows::<L, BLOCK>(l, &hd, dm, h, i, (y, g), &mut s);
        }
        for i in whole..t {
            backward_rows::<L, 1>(l, &hd, dm, h, i, (y, g), &mut s);
        }
        for i in 0..t {
            let tok = &mut dx[i * 3 * d..(i + 1) * 3 * d];
            tok[h * dh..(h + 1) * dh].copy_from_slice(&s.dq[i * dh..(i + 1) * dh]);
            for c in 0..dh {
                tok[d + h * dh + c] = s.dkt[c * tp + i];
                tok[2 * d + h * dh + c] = s.dvt[c * tp + i];
            }
        }
    }
}
