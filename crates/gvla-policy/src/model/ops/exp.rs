//! `e^x` for f32 without libm, so the loops that call it auto-vectorise: Cody–Waite range
//! reduction, the Cephes `expf` polynomial, the exponent set through the float's bits.
//! Shared by the libm-free GELU and the fused attention's softmax.

/// `e^x` for f32, relative error ≈ 2e-7 over the clamped range [−87, 88] (outside it the
/// value of the nearest end: the callers only need `1 + e^{2u}` to saturate cleanly).
#[inline(always)]
pub(crate) fn exp_poly(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = nearest_power(x);
    // r = x − n·ln 2 in two parts, |r| ≤ ln 2 / 2.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // 2^n through the exponent bits; n ∈ [−126, 127] after the clamp, so n + 127 + 2^23 is
    // an exact integer below 2^24 whose low bits are n + 127: the float's own bits give the
    // biased exponent. (`n as i32` is a saturating cast, which the vectoriser scalarised into
    // a conversion, two compares and an insert per lane: a sixth of the row step's GELU,
    // `perf annotate`, BENCHMARKS.md, session 23.)
    e * f32::from_bits((n + BIASED).to_bits() << 23)
}

/// 1.5·2²³: `(x + it) − it` is `x` rounded to the nearest integer (ties to even) for |x| <
/// 2²², the spacing of floats there being 1; and for an integer 0 ≤ n < 2²² the low bits of
/// `n + it` are `n`'s. No libm `roundf`, no float-to-integer cast (a saturating cast does
/// not vectorise). One home: `exp_poly`, its vector form in `ops::lanes` and the image
/// resize's rounding use it.
pub(crate) const ROUND_SHIFT: f32 = 12_582_912.0;

/// n = round(x · log₂ e), to nearest by [`ROUND_SHIFT`] (exact for |n| < 2^22).
#[inline(always)]
fn nearest_power(x: f32) -> f32 {
    (x * std::f32::consts::LOG2_E + ROUND_SHIFT) - ROUND_SHIFT
}

/// 127 + 2^23: added to an integer n ∈ [−126, 127], the sum's low 9 bits are n + 127.
const BIASED: f32 = 8_388_735.0;

#[cfg(test)]
mod tests {
    use super::*;

    /// The exponent through the float's bits equals the integer cast's for every n the
    /// clamp allows, and for every f32 input in the clamp's range a stride covers.
    #[test]
    fn the_bits_exponent_equals_the_cast() {
        for n in -126..=127i32 {
            let f = n as f32;
            assert_eq!(
                (f + BIASED).to_bits() << 23,
                ((n + 127) as u32) << 23,
                "n {n}"
            );
        }
        let n = |x: f32| nearest_power(x.clamp(-87.0, 88.0));
        let cast = |x: f32| ((n(x) as i32 + 127) as u32) << 23;
        let bits = |x: f32| (n(x) + BIASED).to_bits() << 23;
        // Every 997th f32 in [0, 100], both signs (past the clamp on either side).
        for u in (0..=100f32.to_bits()).step_by(997) {
            let x = f32::from_bits(u);
            assert_eq!(bits(x), cast(x), "x {x}");
            assert_eq!(bits(-x), cast(-x), "x -{x}");
        }
    }

    #[test]
    fn exp_poly_matches_libm_over_the_range() {
        for i in -870..=880 {
            let x = i as f32 * 0.1;
            let (got, want) = (exp_poly(x) as f64, (x as f64).exp());
            assert!(((got - want) / want).abs() < 5e-7, "e^{x}: {got} vs {want}");
        }
    }
}
