//! The loops of the fused attention, for blocks of `R` query rows at once.
//!
//! Why blocks: one query row at a time, each key row of kᵀ or vᵀ is loaded (and each score
//! row loaded and stored) once per head dimension for a single multiply-add per element, so
//! the loops wait on memory, not on the vector unit (the attention was a quarter of a
//! training step at sequence 160, BENCHMARKS.md). A block of [`BLOCK`] rows loads each key
//! row once for `BLOCK` rows, their partial scores held in registers.
//!
//! **The same bits as one row at a time**: every output element is computed with the same
//! f32 operations in the same order — a score from 0 adding the head dimensions in order,
//! a dot product in 8 interleaved lanes summed in lane order, a key gradient adding the
//! rows in order. Blocks start at multiples of [`BLOCK`] (a divisor of [`LANES`]), so the
//! rows of a block share their padded key count; the last `T mod BLOCK` rows run as blocks
//! of one. A test runs every row as a block of one and compares every bit.

use super::{padded, Dims, Head, LANES};
use crate::model::ops::exp_poly;

/// Query rows per block.
pub(super) const BLOCK: usize = 4;
const _: () = assert!(LANES.is_multiple_of(BLOCK));

/// Eight consecutive floats from `s`, as one vector load.
#[inline(always)]
fn lane(s: &[f32]) -> [f32; LANES] {
    let mut a = [0.0; LANES];
    a.copy_from_slice(&s[..LANES]);
    a
}

/// A reduction over 8 interleaved lanes, then across them: the lanes are plain arrays, so
/// the loop vectorises (a single running value would be one serial chain), and the order of
/// operations, so the result, is the same on every vector unit.
#[inline(always)]
pub(super) fn lanes(x: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = f(*a, v);
        }
    }
    let mut r = acc.into_iter().fold(init, &f);
    for &v in rest {
        r = f(r, v);
    }
    r
}

/// `a · b` over 8 interleaved lanes (see [`lanes`]); `a` and `b` of one length.
#[inline(always)]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    let mut r = acc.into_iter().sum::<f32>();
    for (&u, &v) in ra.iter().zip(rb) {
        r += u * v;
    }
    r
}

/// `out[r][..np] = Σ_c a[r][c] · m[c][..np]` for `R` rows `a` (`dh` each, contiguous) and
/// a transposed matrix `m [dh][tp]`; `out` rows `tp` apart. Each sum starts at 0 and adds
/// the head dimensions in order.
#[inline(always)]
fn rows_times_t<const R: usize>(a: &[f32], m: &[f32], dm: &Dims, np: usize, out: &mut [f32]) {
    let (tp, dh) = (dm.tp, dm.dh);
    for j in (0..np).step_by(LANES) {
        let mut acc = [[0.0f32; LANES]; R];
        for c in 0..dh {
            let mv = lane(&m[c * tp + j..]);
            for (r, acc) in acc.iter_mut().enumerate() {
                let s = a[r * dh + c];
                for (o, &v) in acc.iter_mut().zip(&mv) {
                    *o += s * v;
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            out[r * tp + j..r * tp + j + LANES].copy_from_slice(acc);
        }
    }
}

/// `R` dot products `p[r][..np] · k` ([`dot`]'s lanes and order), `p` rows `tp` apart.
#[inline(always)]
fn dots<const R: usize>(p: &[f32], tp: usize, k: &[f32]) -> [f32; R] {
    let mut acc = [[0.0f32; LANES]; R];
    for j in (0..k.len()).step_by(LANES) {
        let kv = lane(&k[j..]);
        for (r, acc) in acc.iter_mut().enumerate() {
            let pv = lane(&p[r * tp + j..]);
            for ((s, &u), &v) in acc.iter_mut().zip(&pv).zip(&kv) {
                *s += u * v;
            }
        }
    }
    acc.map(|a| a.into_iter().sum::<f32>())
}

/// `y += Σ_r coef[r] · x[r][..y.len()]`, the rows added in order, `x` rows `tp` apart.
#[inline(always)]
fn axpy_rows<const R: usize>(y: &mut [f32], coef: [f32; R], x: &[f32], tp: usize) {
    for j in (0..y.len()).step_by(LANES) {
        let mut yv = lane(&y[j..]);
        for (r, &a) in coef.iter().enumerate() {
            let xv = lane(&x[r * tp + j..]);
            for (o, &v) in yv.iter_mut().zip(&xv) {
                *o += a * v;
            }
        }
        y[j..j + LANES].copy_from_slice(&yv);
    }
}

/// `p[..np]` (scores of keys `j < n`) ← their softmax at `scale`, exactly 0 from key `n` on
/// (so the padding adds nothing wherever `p` multiplies).
#[inline(always)]
fn softmax_row(p: &mut [f32], n: usize, scale: f32) {
    let m = lanes(&p[..n], f32::NEG_INFINITY, f32::max);
    // Exponentials in a loop of their own (no running sum in it), so it vectorises.
    for s in p.iter_mut() {
        *s = exp_poly((*s - m) * scale);
    }
    p[n..].fill(0.0);
    let inv = 1.0 / lanes(p, 0.0, |a, b| a + b);
    p.iter_mut().for_each(|s| *s *= inv);
}

/// Rows `i0..i0 + R` of `p` (`tp` apart) ← the softmax over keys `j ≤ i` of `scale · q_i ·
/// k_j`. Returns the rows' shared padded key count.
#[inline(always)]
fn probs<const R: usize>(hd: &Head, dm: &Dims, i0: usize, p: &mut [f32]) -> usize {
    let np = padded(i0 + R);
    debug_assert!(R == 1 || (i0.is_multiple_of(R) && padded(i0 + 1) == np));
    rows_times_t::<R>(&hd.q[i0 * dm.dh..(i0 + R) * dm.dh], &hd.kt, dm, np, p);
    for r in 0..R {
        softmax_row(&mut p[r * dm.tp..r * dm.tp + np], i0 + r + 1, dm.scale);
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

/// Forward of rows `i0..i0 + R` of head `h`: `y [T, d]`.
#[inline(always)]
fn forward_rows<const R: usize>(
    hd: &Head,
    dm: &Dims,
    h: usize,
    i0: usize,
    p: &mut [f32],
    y: &mut [f32],
) {
    let (d, dh) = (dm.d, dm.dh);
    let np = probs::<R>(hd, dm, i0, p);
    for c in 0..dh {
        let o = dots::<R>(p, dm.tp, Head::key_row(&hd.vt, dm.tp, c, np));
        for (r, &v) in o.iter().enumerate() {
            y[(i0 + r) * d + h * dh + c] = v;
        }
    }
}

/// Forward for one batch element: `x [T, 3d]` → `y [T, d]`.
#[inline(always)]
pub(super) fn forward_one(x: &[f32], y: &mut [f32], dm: &Dims, blocked: bool) {
    let mut hd = Head::new(dm);
    let mut p = vec![0.0f32; BLOCK * dm.tp];
    for h in 0..dm.heads {
        hd.load(x, dm, h);
        let whole = whole_blocks(dm.t, blocked);
        for i in (0..whole).step_by(BLOCK) {
            forward_rows::<BLOCK>(&hd, dm, h, i, &mut p, y);
        }
        for i in whole..dm.t {
            forward_rows::<1>(&hd, dm, h, i, &mut p, y);
        }
    }
}

/// A head's backward scratch: probabilities and score gradients of a block (rows `tp`
/// apart), the block's upstream gradients `[R][dh]`, dq `[T][dh]`, dkᵀ and dvᵀ `[dh][tp]`.
struct Grads {
    p: Vec<f32>,
    ds: Vec<f32>,
    gb: Vec<f32>,
    dq: Vec<f32>,
    dkt: Vec<f32>,
    dvt: Vec<f32>,
}

/// Backward of rows `i0..i0 + R` of head `h`: dq rows, and their terms of dk and dv.
#[inline(always)]
fn backward_rows<const R: usize>(
    hd: &Head,
    dm: &Dims,
    h: usize,
    i0: usize,
    yg: (&[f32], &[f32]),
    s: &mut Grads,
) {
    let (y, g) = yg;
    let (tp, d, dh) = (dm.tp, dm.d, dm.dh);
    let np = probs::<R>(hd, dm, i0, &mut s.p);
    let mut gy = [0.0f32; R];
    for (r, gy) in gy.iter_mut().enumerate() {
        let row = (i0 + r) * d + h * dh..(i0 + r) * d + (h + 1) * dh;
        // Σ_j p_ij · dp_ij = g_i · y_i (y_i = Σ_j p_ij v_j).
        *gy = dot(&g[row.clone()], &y[row.clone()]);
        s.gb[r * dh..(r + 1) * dh].copy_from_slice(&g[row]);
    }
    rows_times_t::<R>(&s.gb[..R * dh], &hd.vt, dm, np, &mut s.ds);
    for (r, &gy) in gy.iter().enumerate() {
        let (ds, p) = (&mut s.ds[r * tp..r * tp + np], &s.p[r * tp..r * tp + np]);
        for (v, &pj) in ds.iter_mut().zip(p) {
            *v = pj * (*v - gy) * dm.scale;
        }
    }
    for c in 0..dh {
        let o = dots::<R>(&s.ds, tp, Head::key_row(&hd.kt, tp, c, np));
        for (r, &v) in o.iter().enumerate() {
            s.dq[(i0 + r) * dh + c] = v;
        }
        let (gc, qc) = (
            std::array::from_fn(|r| s.gb[r * dh + c]),
            std::array::from_fn(|r| hd.q[(i0 + r) * dh + c]),
        );
        axpy_rows::<R>(&mut s.dvt[c * tp..c * tp + np], gc, &s.p, tp);
        axpy_rows::<R>(&mut s.dkt[c * tp..c * tp + np], qc, &s.ds, tp);
    }
}

/// Backward for one batch element: `dx [T, 3d]` from the input `x`, the output `y` and its
/// gradient `g` (both `[T, d]`). dq row by row; dk and dv accumulate transposed, along keys.
#[inline(always)]
pub(super) fn backward_one(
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
        p: vec![0.0; BLOCK * tp],
        ds: vec![0.0; BLOCK * tp],
        gb: vec![0.0; BLOCK * dh],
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
            backward_rows::<BLOCK>(&hd, dm, h, i, (y, g), &mut s);
        }
        for i in whole..t {
            backward_rows::<1>(&hd, dm, h, i, (y, g), &mut s);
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
