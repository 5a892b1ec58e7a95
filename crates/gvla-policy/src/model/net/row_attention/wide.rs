//! The scores and the weighted values in AVX-512's 16-float registers (`pulp`'s safe
//! intrinsics; the caller runs inside the kernels' AVX-512 dispatch, so every operation
//! inlines).
//!
//! Why the values too: in 8-lane vectors the full preset's 96 columns took two passes over
//! a row's values (eight vectors, then four), each vector with its own broadcast weight,
//! some 9 % of a slow decision (`perf`, BENCHMARKS.md, session 28). In 16-float registers
//! one pass holds all six; a register that spans two heads (head width 24) takes its two
//! halves' weights by one blend of two broadcasts. Per output element the same multiplies
//! and adds in key order, so the same bits.

use super::{Pass, KEY_BLOCK, W};
use core::arch::x86_64::__m512;
use pulp::x86::V4;

/// [`super::block_scores`] of a whole block, its sixteen keys one per lane, times
/// `scale`, into `out [16]`: every lane the same multiplies and adds in the same order,
/// so the same bits as the two halves in 8-lane vectors.
#[inline(always)]
pub(super) fn block_scores(
    v: V4,
    qh: &[f32],
    kh: &[[f32; KEY_BLOCK]],
    scale: f32,
    out: &mut [f32],
) {
    let f = v.avx512f;
    let whole = qh.len() / W * W;
    let k = |i: usize| pulp::cast::<[f32; KEY_BLOCK], __m512>(kh[i]);
    let term = |i: usize| f._mm512_mul_ps(f._mm512_set1_ps(qh[i]), k(i));
    let mut s = f._mm512_setzero_ps();
    for ln in 0..W {
        let mut a = f._mm512_setzero_ps();
        for i in (ln..whole).step_by(W) {
            a = f._mm512_add_ps(a, term(i));
        }
        s = if ln == 0 { a } else { f._mm512_add_ps(s, a) };
    }
    for i in whole..qh.len() {
        s = f._mm512_add_ps(s, term(i));
    }
    let scores: [f32; KEY_BLOCK] = pulp::cast(f._mm512_mul_ps(s, f._mm512_set1_ps(scale)));
    out.copy_from_slice(&scores);
}

/// Floats per AVX-512 register.
const R: usize = 16;
/// Output registers one pass over the keys holds (of 32: twelve accumulators leave room for
/// the values and the weights).
const MAX_REGS: usize = 12;

/// [`Pass::weighted_values`] over all `d` output columns in 16-float registers:
/// `out[c] = 0 + Σ_j p[head(c)][j] · v_j[c]` over the keys in order (a multiply, then an
/// add). `d` a multiple of sixteen and `dh` of eight, so each 8-float half of a register
/// lies in one head.
#[inline(always)]
pub(super) fn weighted_values(
    v: V4,
    p: &[f32],
    values: &[f32],
    (d, dh): (usize, usize),
    (t, tp): (usize, usize),
    out: &mut [f32],
) {
    let mut c0 = 0;
    while c0 < d {
        let pass = Pass {
            p,
            values,
            d,
            dh,
            t,
            tp,
            c0,
        };
        let nr = ((d - c0) / R).min(MAX_REGS);
        match nr {
            12 => pass.run_wide::<12>(v, out),
            11 => pass.run_wide::<11>(v, out),
            10 => pass.run_wide::<10>(v, out),
            9 => pass.run_wide::<9>(v, out),
            8 => pass.run_wide::<8>(v, out),
            7 => pass.run_wide::<7>(v, out),
            6 => pass.run_wide::<6>(v, out),
            5 => pass.run_wide::<5>(v, out),
            4 => pass.run_wide::<4>(v, out),
            3 => pass.run_wide::<3>(v, out),
            2 => pass.run_wide::<2>(v, out),
            _ => pass.run_wide::<1>(v, out),
        }
        c0 += nr * R;
    }
}

impl Pass<'_> {
    /// Columns `c0 .. c0 + 16·NR` in AVX-512 registers, the `NR` accumulators in registers.
    #[inline(always)]
    fn run_wide<const NR: usize>(&self, v: V4, out: &mut [f32]) {
        let f = v.avx512f;
        let Self {
            p,
            values,
            d,
            dh,
            t,
            tp,
            c0,
        } = *self;
        // Where register r's low and high halves' heads' probabilities start in `p`: heads
        // found by walking the columns (one division per pass; a division and an array of
        // slices per register, built by `array::from_fn`, cost more than the keys' loop of
        // a short row, `perf`, BENCHMARKS.md, session 28). `dh` ≥ 8, so a half starting in
        // head h's last eight columns starts head h + 1.
        let (mut lo, mut hi) = ([0usize; NR], [0usize; NR]);
        let mut h = c0 / dh;
        let mut next = (h + 1) * dh;
        for r in 0..NR {
            let c = c0 + r * R;
            while c >= next {
                h += 1;
                next += dh;
            }
            lo[r] = h * tp;
            hi[r] = if c + W >= next { (h + 1) * tp } else { h * tp };
        }
        let mut acc = [f._mm512_setzero_ps(); NR];
        for (j, vr) in values.chunks_exact(d).take(t).enumerate() {
            let (vc, _) = vr[c0..c0 + NR * R].as_chunks::<R>();
            for r in 0..NR {
                let low = f._mm512_set1_ps(p[lo[r] + j]);
                let w = if lo[r] == hi[r] {
                    low
                } else {
                    f._mm512_mask_blend_ps(0xFF00, low, f._mm512_set1_ps(p[hi[r] + j]))
                };
                let x = pulp::cast::<[f32; R], __m512>(vc[r]);
                acc[r] = f._mm512_add_ps(acc[r], f._mm512_mul_ps(w, x));
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let o = c0 + r * R;
            out[o..o + R].copy_from_slice(&pulp::cast::<__m512, [f32; R]>(*a));
        }
    }
}
