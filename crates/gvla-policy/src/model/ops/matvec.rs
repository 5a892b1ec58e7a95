//! Rows times a weight matrix for the row decoder (`model::net::row_step`): every output is
//! one fused multiply-add chain over the inner index in order from 0,
//! `out[r][j] = fma(x[r][K−1], w[K−1][j], … fma(x[r][0], w[0][j], 0))`.
//!
//! Why this order: it is the one candle's gemm computes a row of a product in once M is at
//! least the network's measured minimum (`MicroVlaNet::min_rows`), measured on this CPU for
//! every weight shape of the `full`, `tiny` and width-128 models. The caller checks it per
//! network and shape against candle's own product before it uses this kernel, so a CPU or a
//! gemm version that sums in another order keeps the candle path.
//!
//! The weight comes k-major (`wt [K, N]`, the transpose of a linear layer's `[N, K]`), so the
//! vector lanes run along outputs (no horizontal sums) and [`ROWS`] rows share every weight
//! load. Written in the 8-lane vectors of `ops::lanes` (AVX2 registers or plain arrays); the
//! values do not depend on which (a fused multiply-add rounds once, in every unit).

use super::lanes::{Lane, Lanes};

/// Floats per vector (`ops::lanes`).
const W: usize = 8;
/// Rows per block: each weight vector is loaded once for this many rows.
const ROWS: usize = 6;

/// `out [R, N] = x [R, K] · wt [K, N]`, each output one FMA chain over `k` in order, in the
/// vectors of `l` (the caller runs inside a `lanes::dispatch` kernel). `xt` holds a block's
/// transposed rows; the caller keeps it across calls (a fresh zero-filled one per block
/// was some 3 % of a slow decision, `perf`, BENCHMARKS.md, session 28). Its contents are
/// not read.
#[inline(always)]
pub(crate) fn rows_times<L: Lanes>(
    l: L,
    x: &[f32],
    k: usize,
    wt: &[f32],
    n: usize,
    out: &mut [f32],
    xt: &mut Vec<f32>,
) {
    let rows = x.len().checked_div(k).unwrap_or(0);
    // As few blocks as `ROWS` allows, their sizes within one of each other (7 rows as 4 + 3,
    // not 6 + 1): a block streams the whole weight once whatever its rows, and a block of
    // one to three rows has too few independent FMA chains to keep the units busy, so a
    // short last block cost nearly what a full one does (a step's products at 7 rows took
    // 1.6× those at 6, BENCHMARKS.md, session 24).
    let blocks = rows.div_ceil(ROWS);
    let mut r0 = 0;
    for b in 0..blocks {
        let nr = rows / blocks + usize::from(b < rows % blocks);
        let xb = &x[r0 * k..(r0 + nr) * k];
        let ob = &mut out[r0 * n..(r0 + nr) * n];
        // 8 to 12 accumulator vectors per block (6 × 2 at six rows, 1 × 10 alone; with
        // AVX-512's 32 registers of 16 floats, 12 to 24: 6 × 4 to 1 × 12): one FMA
        // chain per vector waits on the FMA latency at every step, so fewer rows take more
        // columns at once (each output's own chain, and so its bits, unchanged). AVX2 has
        // sixteen registers: the array form this replaces held sixteen accumulators (4 rows
        // × 32 columns) and spilled them to the stack inside the inner loop (`perf annotate`
        // of the served decision, BENCHMARKS.md, session 19), as did a first 4 × 3 here.
        match nr {
            6 => block::<L, 6, 2, 4>(l, xb, k, wt, n, ob, xt),
            5 => block::<L, 5, 2, 4>(l, xb, k, wt, n, ob, xt),
            4 => block::<L, 4, 2, 6>(l, xb, k, wt, n, ob, xt),
            3 => block::<L, 3, 3, 8>(l, xb, k, wt, n, ob, xt),
            2 => block::<L, 2, 4, 10>(l, xb, k, wt, n, ob, xt),
            _ => block::<L, 1, 10, 12>(l, xb, k, wt, n, ob, xt),
        }
        r0 += nr;
    }
}

/// [`rows_times`] for `R` rows: where the unit has AVX-512, groups of `CW` 16-float vectors
/// of columns, then groups of 8, 6, 4 and 2 (those narrower than `CW`), then single ones;
/// then groups of `C` 8-float vectors, then of 4 and 2 (where `C` is larger), then single
/// vectors, then the remaining columns one at a time (the same chain everywhere, so the
/// same bits).
#[inline(always)]
fn block<L: Lanes, const R: usize, const C: usize, const CW: usize>(
    l: L,
    x: &[f32],
    k: usize,
    wt: &[f32],
    n: usize,
    out: &mut [f32],
    xt: &mut Vec<f32>,
) {
    // The block's rows transposed (`[k][R]`): the inner loops walk the weight rows and
    // these together, with no index to check. Filled row by row (contiguous reads, no index
    // checks in the inner loop): gathered column by column, with an index check per
    // element, the transposition was 3.7 % of a served decision (`perf`, BENCHMARKS.md,
    // session 21).
    // Every element is written: the block has exactly `R` rows.
    if xt.len() < k * R {
        xt.resize(k * R, 0.0);
    }
    let (xt, _) = xt[..k * R].as_chunks_mut::<R>();
    for (r, row) in x.chunks_exact(k).take(R).enumerate() {
        for (t, &v) in xt.iter_mut().zip(row) {
            t[r] = v;
        }
    }
    let mut j0 = 0;
    // The columns left after the widest groups go in narrower groups (8, 6, 4, then 2
    // vectors) before single ones: sent straight to single vectors, a row alone ran one
    // dependent FMA chain per vector over the whole inner index (96 of the 288 columns of
    // `qkv`, all 96 of the output products), waiting on the FMA's latency at every step.
    #[cfg(target_arch = "x86_64")]
    if let Some(v4) = l.v4() {
        j0 = wide::columns::<R, CW>(v4, xt, wt, n, out, j0);
        if CW > 8 {
            j0 = wide::columns::<R, 8>(v4, xt, wt, n, out, j0);
        }
        if CW > 6 {
            j0 = wide::columns::<R, 6>(v4, xt, wt, n, out, j0);
        }
        if CW > 4 {
            j0 = wide::columns::<R, 4>(v4, xt, wt, n, out, j0);
        }
        if CW > 2 {
            j0 = wide::columns::<R, 2>(v4, xt, wt, n, out, j0);
        }
        j0 = wide::columns::<R, 1>(v4, xt, wt, n, out, j0);
    }
    j0 = columns::<L, R, C>(l, xt, wt, n, out, j0);
    if C > 4 {
        j0 = columns::<L, R, 4>(l, xt, wt, n, out, j0);
    }
    if C > 2 {
        j0 = columns::<L, R, 2>(l, xt, wt, n, out, j0);
    }
    let j0 = columns::<L, R, 1>(l, xt, wt, n, out, j0);
    for j in j0..n {
        for (r, o) in out.chunks_mut(n).take(R).enumerate() {
            let mut a = 0f32;
            for kk in 0..k {
                a = x[r * k + kk].mul_add(wt[kk * n + j], a);
            }
            o[j] = a;
        }
    }
}

/// The groups of `C` whole vectors of columns from column `j0` on, for the transposed rows
/// `xt`; returns the first column left over.
#[inline(always)]
fn columns<L: Lanes, const R: usize, const C: usize>(
    l: L,
    xt: &[[f32; R]],
    wt: &[f32],
    n: usize,
    out: &mut [f32],
    mut j0: usize,
) -> usize {
    while j0 + C * W <= n {
        let mut acc = [[l.splat(0.0); C]; R];
        for (wrow, xk) in wt.chunks_exact(n).zip(xt) {
            let (w, _) = wrow[j0..j0 + C * W].as_chunks::<W>();
            for (&xv, acc_r) in xk.iter().zip(acc.iter_mut()) {
                let xv = l.splat(xv);
                for (a, wc) in acc_r.iter_mut().zip(w) {
                    *a = l.fma(xv, l.load(wc), *a);
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            for (c, a) in acc_r.iter().enumerate() {
                let o = r * n + j0 + c * W;
                let v: Lane = l.array(*a);
                out[o..o + W].copy_from_slice(&v);
            }
        }
        j0 += C * W;
    }
    j0
}

/// [`columns`] in AVX-512's 16-float registers (`pulp`'s safe `V4` wrappers; the caller
/// runs inside the kernels' `pulp` dispatch, compiled for AVX-512 where the CPU has it, so
/// every operation inlines). The same FMA chains, twice the columns per instruction.
#[cfg(target_arch = "x86_64")]
mod wide {
    use pulp::{f32x16, x86::V4};

    /// Floats per AVX-512 vector.
    const W16: usize = 16;

    #[inline(always)]
    pub(super) fn columns<const R: usize, const C: usize>(
        v: V4,
        xt: &[[f32; R]],
        wt: &[f32],
        n: usize,
        out: &mut [f32],
        mut j0: usize,
    ) -> usize {
        while j0 + C * W16 <= n {
            let mut acc = [[v.splat_f32x16(0.0); C]; R];
            for (wrow, xk) in wt.chunks_exact(n).zip(xt) {
                let (w, _) = wrow[j0..j0 + C * W16].as_chunks::<W16>();
                for (&xv, acc_r) in xk.iter().zip(acc.iter_mut()) {
                    let xv = v.splat_f32x16(xv);
                    for (a, wc) in acc_r.iter_mut().zip(w) {
                        let wv: f32x16 = pulp::cast(*wc);
                        *a = v.mul_add_f32x16(xv, wv, *a);
                    }
                }
            }
            for (r, acc_r) in acc.iter().enumerate() {
                for (c, a) in acc_r.iter().enumerate() {
                    let o = r * n + j0 + c * W16;
                    let lanes: [f32; W16] = pulp::cast(*a);
                    out[o..o + W16].copy_from_slice(&lanes);
                }
            }
            j0 += C * W16;
        }
        j0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::lanes::{self, LanesFn};

    /// `rows_times` of every row count 1–14 (one to three blocks) and a few widths (the
    /// network's 96 and 288, every kind of column group and remainder), checked against the
    /// scalar FMA chain.
    #[derive(Clone)]
    struct Check;

    impl LanesFn for Check {
        type Output = ();

        fn run<L: Lanes>(self, l: L) {
            let k = 37;
            for n in [
                5,
                96,
                149,
                268,
                288,
                12 * W + 4 * W + W + 3,
                24 * 16 + 16 + 8 + 3,
            ] {
                for rows in 1..=14 {
                    let x: Vec<f32> = (0..rows * k)
                        .map(|i| ((i * 7) % 13) as f32 * 0.37 - 2.0)
                        .collect();
                    let wt: Vec<f32> = (0..k * n)
                        .map(|i| ((i * 5) % 11) as f32 * 0.21 - 1.1)
                        .collect();
                    let mut out = vec![f32::NAN; rows * n];
                    rows_times(l, &x, k, &wt, n, &mut out, &mut Vec::new());
                    for r in 0..rows {
                        for j in 0..n {
                            let want =
                                (0..k).fold(0f32, |a, kk| x[r * k + kk].mul_add(wt[kk * n + j], a));
                            assert_eq!(
                                out[r * n + j].to_bits(),
                                want.to_bits(),
                                "n {n} row {r} col {j}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// Every output is the scalar FMA chain, whatever block and remainder it fell in, on
    /// plain arrays and (where the CPU has them) AVX2 and AVX-512 registers.
    #[test]
    fn each_output_is_the_in_order_fma_chain() {
        lanes::on_every_unit(Check);
    }
}
