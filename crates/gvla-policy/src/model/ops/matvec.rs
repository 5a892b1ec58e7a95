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
//! load. Called inside a `pulp` kernel, so the lane loops compile to the CPU's FMA unit; the
//! values do not depend on it (a fused multiply-add rounds once, in every unit).

/// Output columns per block: one AVX-512 or two AVX2 registers per row.
const COLS: usize = 16;
/// Rows per block: each weight vector is loaded once for this many rows.
const ROWS: usize = 4;

/// `out [R, N] = x [R, K] · wt [K, N]`, each output one FMA chain over `k` in order.
#[inline(always)]
pub(crate) fn rows_times(x: &[f32], k: usize, wt: &[f32], n: usize, out: &mut [f32]) {
    let rows = x.len().checked_div(k).unwrap_or(0);
    let mut r0 = 0;
    while r0 < rows {
        let nr = (rows - r0).min(ROWS);
        let xb = &x[r0 * k..(r0 + nr) * k];
        let ob = &mut out[r0 * n..(r0 + nr) * n];
        // Column blocks in flight per row group: one FMA chain per 16 outputs waits on the
        // FMA latency every step, so fewer rows take more column blocks at once (the chains
        // are independent; each output's own chain and so its bits are unchanged). At most
        // 8 accumulator blocks: 8 AVX-512 registers (AVX2 machines spill some, correctly).
        match nr {
            4 => block::<4, 2>(xb, k, wt, n, ob),
            3 => block::<3, 2>(xb, k, wt, n, ob),
            2 => block::<2, 4>(xb, k, wt, n, ob),
            _ => block::<1, 4>(xb, k, wt, n, ob),
        }
        r0 += nr;
    }
}

/// [`rows_times`] for `R` rows: groups of `C` [`COLS`]-wide column blocks in registers, then
/// single blocks, then the remaining columns one at a time (the same chain, so the same bits).
#[inline(always)]
fn block<const R: usize, const C: usize>(
    x: &[f32],
    k: usize,
    wt: &[f32],
    n: usize,
    out: &mut [f32],
) {
    let j0 = columns::<R, C>(x, k, wt, n, out, 0);
    let j0 = columns::<R, 1>(x, k, wt, n, out, j0);
    for j in j0..n {
        for r in 0..R {
            let mut a = 0f32;
            for kk in 0..k {
                a = x[r * k + kk].mul_add(wt[kk * n + j], a);
            }
            out[r * n + j] = a;
        }
    }
}

/// The groups of `C` whole column blocks from column `j0` on; returns the first column
/// left over.
#[inline(always)]
fn columns<const R: usize, const C: usize>(
    x: &[f32],
    k: usize,
    wt: &[f32],
    n: usize,
    out: &mut [f32],
    mut j0: usize,
) -> usize {
    while j0 + C * COLS <= n {
        let mut acc = [[[0f32; COLS]; C]; R];
        for kk in 0..k {
            let w = &wt[kk * n + j0..kk * n + j0 + C * COLS];
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let xv = x[r * k + kk];
                for (acc_rc, wc) in acc_r.iter_mut().zip(w.chunks_exact(COLS)) {
                    for (a, &wv) in acc_rc.iter_mut().zip(wc) {
                        *a = xv.mul_add(wv, *a);
                    }
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            for (c, acc_rc) in acc_r.iter().enumerate() {
                let o = r * n + j0 + c * COLS;
                out[o..o + COLS].copy_from_slice(acc_rc);
            }
        }
        j0 += C * COLS;
    }
    j0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every output is the scalar FMA chain, whatever block and remainder it fell in.
    #[test]
    fn each_output_is_the_in_order_fma_chain() {
        let (k, n) = (37, 9 * COLS + 5);
        for rows in 1..=9 {
            let x: Vec<f32> = (0..rows * k)
                .map(|i| ((i * 7) % 13) as f32 * 0.37 - 2.0)
                .collect();
            let wt: Vec<f32> = (0..k * n)
                .map(|i| ((i * 5) % 11) as f32 * 0.21 - 1.1)
                .collect();
            let mut out = vec![f32::NAN; rows * n];
            rows_times(&x, k, &wt, n, &mut out);
            for r in 0..rows {
                for j in 0..n {
                    let want = (0..k).fold(0f32, |a, kk| x[r * k + kk].mul_add(wt[kk * n + j], a));
                    assert_eq!(out[r * n + j].to_bits(), want.to_bits(), "row {r} col {j}");
                }
            }
        }
    }
}
