//! The layer norm's loops, eight rows at a time in the 8-lane vectors of `ops::lanes`:
//! lane `r` of every vector is row `r` of a group, so each row's sums run over its elements
//! in order, exactly as one row alone, while the eight rows' chains of dependent adds
//! overlap. Why: a row's mean, variance and gradient means are each `d` adds waiting on
//! the one before, and the layer norms were 8.5 % of a training step (forward, input
//! gradient, gain gradient; BENCHMARKS.md, session 19). Rows reach the lanes through a
//! transposed copy of the group (`[d][8]`), so no loop gathers.
//!
//! **The bits of the per-row loops**: the mean and the variance sum from `-0.0` (where
//! `Iterator::sum` for floats starts), `mean(g)` and `mean(g ⊙ y)` from `0.0`, each term in
//! the scalar code's operation order; a test compares every bit with those loops.

use crate::model::ops::lanes::{Lane, Lanes};

/// Rows per group: one per lane.
const G: usize = 8;

/// A group of up to [`G`] rows `x [r, d]` transposed into `t [d]` lanes (lanes past the
/// group's rows keep what they held: they are computed and never read).
#[inline(always)]
fn transpose(x: &[f32], d: usize, t: &mut [Lane]) {
    for (r, row) in x.chunks_exact(d).enumerate() {
        for (tj, &v) in t.iter_mut().zip(row) {
            tj[r] = v;
        }
    }
}

/// Mean and `1/√(var + eps)` of each row of a transposed group.
#[inline(always)]
fn group_stats<L: Lanes>(l: L, t: &[Lane], eps: f32) -> (Lane, Lane) {
    let n = l.splat(t.len() as f32);
    let mut s = l.splat(-0.0);
    for tj in t {
        s = l.add(s, l.load(tj));
    }
    let mean = l.div(s, n);
    let mut q = l.splat(-0.0);
    for tj in t {
        let c = l.sub(l.load(tj), mean);
        q = l.add(q, l.mul(c, c));
    }
    let var = l.array(l.div(q, n));
    (l.array(mean), var.map(|v| 1.0 / (v + eps).sqrt()))
}

/// Mean and `1/√(var + eps)` of every row of `x [rows, d]`.
#[inline(always)]
pub(super) fn stats<L: Lanes>(l: L, x: &[f32], d: usize, eps: f32) -> Vec<(f32, f32)> {
    let mut out = Vec::with_capacity(x.len() / d.max(1));
    let mut t = vec![[0f32; G]; d];
    for g in x.chunks(G * d) {
        transpose(g, d, &mut t);
        let (mean, rstd) = group_stats(l, &t, eps);
        out.extend(mean.into_iter().zip(rstd).take(g.len() / d));
    }
    out
}

thread_local! {
    /// [`norm_rows`]' transposed group, kept by the thread between calls: allocated and
    /// zero-filled per call, with the statistics' vector, it was the largest allocation of
    /// a decode step (`perf`, BENCHMARKS.md, session 29). Lanes past a group's rows hold
    /// whatever an earlier call left there: they are computed and never read.
    static TRANSPOSED: std::cell::Cell<Vec<Lane>> = const { std::cell::Cell::new(Vec::new()) };
}

/// `out = (x − mean) · rstd`, times `gain` where given, for every row of `x [rows, d]`,
/// group by group.
#[inline(always)]
pub(crate) fn norm_rows<L: Lanes>(
    l: L,
    x: &[f32],
    d: usize,
    eps: f32,
    gain: Option<&[f32]>,
    out: &mut [f32],
) {
    if d == 0 {
        return;
    }
    // Taken, not borrowed: a call nested in this one (none is) would find an empty buffer
    // and make its own, where a `RefCell` would panic.
    let mut t = TRANSPOSED.take();
    t.resize(d, [0f32; G]);
    for (xg, og) in x.chunks(G * d).zip(out.chunks_mut(G * d)) {
        transpose(xg, d, &mut t);
        let (mean, rstd) = group_stats(l, &t, eps);
        let rows = xg.chunks_exact(d).zip(og.chunks_exact_mut(d));
        for ((xr, o), (mean, rstd)) in rows.zip(mean.into_iter().zip(rstd)) {
            for (o, &v) in o.iter_mut().zip(xr) {
                *o = (v - mean) * rstd;
            }
            if let Some(g) = gain {
                for (o, &gv) in o.iter_mut().zip(g) {
                    *o *= gv;
                }
            }
        }
    }
    TRANSPOSED.set(t);
}

/// The affine-free norm's input gradient `rstd · (g − mean(g) − y · mean(g ⊙ y))` for
/// every row of `x, g [rows, d]`, `y` the normalised row.
#[inline(always)]
pub(super) fn backward<L: Lanes>(l: L, x: &[f32], g: &[f32], d: usize, eps: f32, out: &mut [f32]) {
    let (mut tx, mut tg) = (vec![[0f32; G]; d], vec![[0f32; G]; d]);
    let n = l.splat(d as f32);
    let groups = x
        .chunks(G * d)
        .zip(g.chunks(G * d))
        .zip(out.chunks_mut(G * d));
    for ((xg, gg), og) in groups {
        transpose(xg, d, &mut tx);
        transpose(gg, d, &mut tg);
        let (mean, rstd) = group_stats(l, &tx, eps);
        let (mv, rv) = (l.load(&mean), l.load(&rstd));
        let (mut gm, mut gym) = (l.splat(0.0), l.splat(0.0));
        for (xj, gj) in tx.iter().zip(&tg) {
            let gv = l.load(gj);
            gm = l.add(gm, gv);
            gym = l.add(gym, l.mul(l.mul(gv, l.sub(l.load(xj), mv)), rv));
        }
        let (gm, gym) = (l.array(l.div(gm, n)), l.array(l.div(gym, n)));
        let rows = xg
            .chunks_exact(d)
            .zip(gg.chunks_exact(d))
            .zip(og.chunks_exact_mut(d));
        for (r, ((xr, gr), o)) in rows.enumerate() {
            let (mean, rstd, gm, gym) = (mean[r], rstd[r], gm[r], gym[r]);
            for ((o, &xv), &gv) in o.iter_mut().zip(xr).zip(gr) {
                let y = (xv - mean) * rstd;
                *o = rstd * (gv - gm - y * gym);
            }
        }
    }
}

/// The gain's gradient `Σ_rows g ⊙ y` over the rows of `x, g [rows, d]` in order.
#[inline(always)]
pub(super) fn gain_grad<L: Lanes>(l: L, x: &[f32], g: &[f32], d: usize, eps: f32) -> Vec<f32> {
    let mut acc = vec![0f32; d];
    let rows = x.chunks_exact(d).zip(g.chunks_exact(d));
    for ((xr, gr), (mean, rstd)) in rows.zip(stats(l, x, d, eps)) {
        for ((a, &xv), &gv) in acc.iter_mut().zip(xr).zip(gr) {
            *a += gv * ((xv - mean) * rstd);
        }
    }
    acc
}
