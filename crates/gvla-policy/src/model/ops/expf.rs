//! `e^x` for f32 with the bits of glibc's `expf` (2.28 on, the build it picks on a CPU with
//! FMA): the algorithm of ARM's optimized-routines — `x·32/ln 2 = k + r`, `2^(k/32)` from a
//! 32-entry table, a cubic in `r`, all in double precision — with the fused multiply-adds
//! where that build has them (read off its machine code: `objdump -d libm.so.6`, glibc
//! 2.36), so its result for every input in the main range is the same f64 arithmetic in the
//! same order, and so the same f32.
//!
//! Why not libm's: inference's softmax (the row decoder's attention, `net::row_attention`,
//! and [`super::softmax_last_dim`]) called `expf` once per score from inside vector
//! kernels, and the call, with the vector registers spilled around it, was most of the
//! attention's cost, itself a quarter of a served decision (`perf`, BENCHMARKS.md, session
//! 21). Written as plain arithmetic, a loop of [`exp_main`] over a slice vectorises. Where
//! glibc's build is this one, every result is unchanged: checked once over all 2³² inputs,
//! the scalar and the AVX-512 pass (session 21), and by the tests below over a stride of
//! them; on any other platform both softmaxes still compute the same function, which no
//! longer depends on the platform's libm.

/// `asuint64(2^(i/32)) − i·2^47` for i in 0..32: glibc's `__exp2f_data.tab`, byte for byte
/// (the shifted exponent bits of `k` are added back in [`exp_main`]).
const TABLE: [u64; 32] = [
    0x3ff0000000000000,
    0x3fefd9b0d3158574,
    0x3fefb5586cf9890f,
    0x3fef9301d0125b51,
    0x3fef72b83c7d517b,
    0x3fef54873168b9aa,
    0x3fef387a6e756238,
    0x3fef1e9df51fdee1,
    0x3fef06fe0a31b715,
    0x3feef1a7373aa9cb,
    0x3feedea64c123422,
    0x3feece086061892d,
    0x3feebfdad5362a27,
    0x3feeb42b569d4f82,
    0x3feeab07dd485429,
    0x3feea47eb03a5585,
    0x3feea09e667f3bcd,
    0x3fee9f75e8ec5f74,
    0x3feea11473eb0187,
    0x3feea589994cce13,
    0x3feeace5422aa0db,
    0x3feeb737b0cdc5e5,
    0x3feec49182a3f090,
    0x3feed503b23e255d,
    0x3feee89f995ad3ad,
    0x3feeff76f2fb5e47,
    0x3fef199bdd85529c,
    0x3fef3720dcef9069,
    0x3fef5818dcfba487,
    0x3fef7c97337b9b5f,
    0x3fefa4afa2a490da,
    0x3fefd0765b6e4540,
];
/// `32 / ln 2` (0x1.71547652b82fep+5).
const INV_LN2_N: f64 = f64::from_bits(0x40471547652b82fe);
/// `1.5·2^52`: adding it rounds to an integer held in the low mantissa bits (also
/// `exp64`'s).
pub(super) const SHIFT: f64 = f64::from_bits(0x4338000000000000);
/// The cubic's coefficients, scaled for `r` in table steps (glibc's `poly_scaled`).
const C0: f64 = f64::from_bits(0x3ebc6af84b912394);
const C1: f64 = f64::from_bits(0x3f2ebfce50fac4f3);
const C2: f64 = f64::from_bits(0x3f962e42ff0c52d6);

/// Whether `x` is in glibc's main range (`|x| < 88`, the top 12 bits of its magnitude
/// below those of 88.0): outside it glibc takes its special cases (overflow, underflow,
/// infinities, NaN).
#[inline(always)]
pub(crate) fn in_main_range(x: f32) -> bool {
    (x.to_bits() >> 20) & 0x7ff < 0x42b
}

/// glibc's main path, branch-free (a loop of it vectorises); its value outside
/// [`in_main_range`] is meaningless and is replaced by the caller ([`expf`]).
#[inline(always)]
pub(crate) fn exp_main(x: f32) -> f32 {
    let xd = f64::from(x);
    let kd = INV_LN2_N.mul_add(xd, SHIFT);
    let ki = kd.to_bits();
    let kd = kd - SHIFT;
    let r = INV_LN2_N.mul_add(xd, -kd);
    let t = TABLE[(ki & 31) as usize].wrapping_add(ki << 47);
    let s = f64::from_bits(t);
    let z = r.mul_add(C0, C1);
    let r2 = r * r;
    let y = r.mul_add(C2, 1.0);
    let y = z.mul_add(r2, y);
    (y * s) as f32
}

/// `e^x`: [`exp_main`] in the main range, the platform's `f32::exp` outside it (0 below
/// −103.97, ∞ above 88.72, NaN for NaN: libm's own special cases, where no rounding
/// question arises).
#[inline(always)]
pub(crate) fn expf(x: f32) -> f32 {
    if in_main_range(x) {
        exp_main(x)
    } else {
        x.exp()
    }
}

/// `out[j] = e^(x[j] − m)` ([`expf`]) for every `j`: one branch-free pass of [`exp_main`]
/// (it vectorises), then [`expf`] of the arguments that left the main range.
#[inline(always)]
pub(crate) fn exp_shifted(x: &[f32], m: f32, out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = exp_main(v - m);
    }
    special_cases(x, m, out);
}

/// The pass after [`exp_main`]'s: [`expf`] of each `x[j] − m` that left the main range,
/// the others already [`expf`]'s bits (one home for both slice passes). Element by element:
/// the attention's rows often hold a few scores far below their max, and recomputing a whole
/// row in scalar code whenever one did was some 3 % of a slow decision (`perf`,
/// BENCHMARKS.md, session 28).
#[inline(always)]
fn special_cases(x: &[f32], m: f32, out: &mut [f32]) {
    for (o, &a) in out.iter_mut().zip(x) {
        if !in_main_range(a - m) {
            *o = expf(a - m);
        }
    }
}

/// [`exp_shifted`] in AVX-512's registers where the CPU has them (the row decoder's
/// attention runs inside `pulp`'s AVX-512 dispatch): [`exp_main`]'s operations on eight
/// lanes of f64, the table through two-register permutes, the same f64 arithmetic in the
/// same order per lane, so the same bits.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn exp_shifted_v4(v: pulp::x86::V4, x: &[f32], m: f32, out: &mut [f32]) {
    let (xs, x_rest) = x.as_chunks::<8>();
    let (os, o_rest) = out.as_chunks_mut::<8>();
    // The range check in the same registers: a scalar scan of every argument after the
    // vector pass was most of this function's time (`perf annotate`, BENCHMARKS.md,
    // session 28).
    let mut main = true;
    for (o, c) in os.iter_mut().zip(xs) {
        let a = c.map(|a| a - m);
        main &= wide::all_in_main_range8(v, a);
        *o = wide::exp_main8(v, a);
    }
    for (o, &a) in o_rest.iter_mut().zip(x_rest) {
        main &= in_main_range(a - m);
        *o = exp_main(a - m);
    }
    if !main {
        special_cases(x, m, out);
    }
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::{C0, C1, C2, INV_LN2_N, SHIFT, TABLE};
    use core::arch::x86_64::{__m256, __m256i, __m512i};
    use pulp::x86::V4;

    /// The table as four vectors of eight entries.
    #[inline(always)]
    fn table(i: usize) -> __m512i {
        let mut t = [0u64; 8];
        t.copy_from_slice(&TABLE[i * 8..i * 8 + 8]);
        pulp::cast(t)
    }

    /// Whether every lane of `x` is in [`super::in_main_range`] (the same test on the bits:
    /// the exponent and the mantissa's top three bits, below `0x42b`).
    #[inline(always)]
    pub(super) fn all_in_main_range8(v: V4, x: [f32; 8]) -> bool {
        let (a, a2) = (v.avx, v.avx2);
        let bits = pulp::cast::<[f32; 8], __m256i>(x);
        let top = a2._mm256_and_si256(a2._mm256_srli_epi32::<20>(bits), a._mm256_set1_epi32(0x7ff));
        let ok = a2._mm256_cmpgt_epi32(a._mm256_set1_epi32(0x42b), top);
        a2._mm256_movemask_epi8(ok) == -1
    }

    /// [`super::exp_main`] of eight lanes.
    #[inline(always)]
    pub(super) fn exp_main8(v: V4, x: [f32; 8]) -> [f32; 8] {
        let f = v.avx512f;
        let xd = f._mm512_cvtps_pd(pulp::cast::<[f32; 8], __m256>(x));
        let inv = f._mm512_set1_pd(INV_LN2_N);
        let shift = f._mm512_set1_pd(SHIFT);
        let kd = f._mm512_fmadd_pd(inv, xd, shift);
        let ki = f._mm512_castpd_si512(kd);
        let kd = f._mm512_sub_pd(kd, shift);
        let r = f._mm512_fmsub_pd(inv, xd, kd);
        // Entry `ki mod 32`: the low four bits pick one of sixteen in each half, bit 4 the half.
        let low = f._mm512_permutex2var_epi64(table(0), ki, table(1));
        let high = f._mm512_permutex2var_epi64(table(2), ki, table(3));
        let upper = f._mm512_test_epi64_mask(ki, f._mm512_set1_epi64(16));
        let t = f._mm512_mask_blend_epi64(upper, low, high);
        let s = f._mm512_castsi512_pd(f._mm512_add_epi64(t, f._mm512_slli_epi64::<47>(ki)));
        let z = f._mm512_fmadd_pd(r, f._mm512_set1_pd(C0), f._mm512_set1_pd(C1));
        let r2 = f._mm512_mul_pd(r, r);
        let y = f._mm512_fmadd_pd(r, f._mm512_set1_pd(C2), f._mm512_set1_pd(1.0));
        let y = f._mm512_fmadd_pd(z, r2, y);
        pulp::cast(f._mm512_cvtpd_ps(f._mm512_mul_pd(y, s)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bit patterns every test sweeps: a stride through all 2³² (every sign, exponent
    /// and a spread of mantissas) and the edges of glibc's ranges.
    fn sweep() -> impl Iterator<Item = f32> {
        let edges = [
            0.0f32,
            -0.0,
            88.0,
            -88.0,
            88.72,
            88.723,
            -103.0,
            -103.28,
            -103.97,
            -104.0,
            f32::MIN_POSITIVE,
            1e-45,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        (0..=u32::MAX)
            .step_by(997)
            .map(f32::from_bits)
            .chain(edges)
            .chain((0..200_000u32).map(|i| -0.5 * i as f32 * 1e-3))
    }

    /// Within one unit in the last place of the f64 exponential: an independent check of
    /// the arithmetic, on any platform.
    #[test]
    fn expf_is_within_one_ulp_of_the_f64_exponential() {
        for x in sweep().filter(|x| x.is_finite() && x.abs() < 87.0) {
            let (got, want) = (expf(x), f64::from(x).exp());
            let ulp = f64::from(got.next_up() - got).max(f64::from(f32::from_bits(1)));
            assert!(
                (f64::from(got) - want).abs() <= ulp,
                "e^{x}: {got} vs {want}"
            );
        }
    }

    /// The bits of the platform's `expf` where that is glibc's FMA build (this project's
    /// machines: x86-64 Linux with FMA); elsewhere the check above stands alone.
    #[test]
    fn expf_gives_glibcs_bits() {
        #[cfg(all(target_os = "linux", target_env = "gnu", target_arch = "x86_64"))]
        let glibc_fma =
            std::is_x86_feature_detected!("fma") && std::is_x86_feature_detected!("avx2");
        #[cfg(not(all(target_os = "linux", target_env = "gnu", target_arch = "x86_64")))]
        let glibc_fma = false;
        if !glibc_fma {
            return;
        }
        for x in sweep() {
            let (got, want) = (expf(x), x.exp());
            assert!(
                got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                "e^{x}: {got:e} vs libm {want:e}"
            );
        }
    }

    /// The slice passes (scalar, and AVX-512 where the CPU has it) equal [`expf`] element
    /// by element, with and without arguments outside the main range, and at lengths that
    /// are not whole vectors.
    #[test]
    fn the_slice_passes_are_expf_of_each_element() {
        let x: Vec<f32> = (0..1003).map(|i| (i as f32 - 700.0) * 0.17).collect();
        let sweep: Vec<f32> = sweep().collect();
        // Every argument in the main range (the vector pass alone).
        let inside: Vec<f32> = (0..37).map(|i| i as f32 * 0.3 - 5.0).collect();
        for (x, m) in [
            (&inside, 1.0f32),
            (&x, 0.0f32),
            (&x, 3.5),
            (&x, -20.0),
            (&x, 60.0),
            (&sweep, 0.0),
        ] {
            let mut want = vec![f32::NAN; x.len()];
            exp_shifted(x, m, &mut want);
            for (&v, &o) in x.iter().zip(&want) {
                assert!(same(o, expf(v - m)), "x {v} m {m}");
            }
            #[cfg(target_arch = "x86_64")]
            if let Some(v4) = pulp::x86::V4::try_new() {
                let mut got = vec![f32::NAN; x.len()];
                exp_shifted_v4(v4, x, m, &mut got);
                for ((&v, &g), &w) in x.iter().zip(&got).zip(&want) {
                    assert!(same(g, w), "AVX-512: x {v} m {m}: {g:e} vs {w:e}");
                }
            }
        }
    }

    /// The same bits, or both NaN.
    fn same(a: f32, b: f32) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }
}
