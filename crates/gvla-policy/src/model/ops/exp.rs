//! `e^x` for f32 without libm, so the loops that call it auto-vectorise: Cody–Waite range
//! reduction, the Cephes `expf` polynomial, the exponent set through the float's bits.
//! Shared by the libm-free GELU and the fused attention's softmax.

/// `e^x` for f32, relative error ≈ 2e-7 over the clamped range [−87, 88] (outside it the
/// value of the nearest end: the callers only need `1 + e^{2u}` to saturate cleanly).
#[inline(always)]
pub(crate) fn exp_poly(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by the 1.5·2^23 shift (exact for |n| < 2^22; no libm `roundf`).
    const SHIFT: f32 = 12_582_912.0;
    let n = (x * std::f32::consts::LOG2_E + SHIFT) - SHIFT;
    // r = x − n·ln 2 in two parts, |r| ≤ ln 2 / 2.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // 2^n through the exponent bits; n ∈ [−126, 127] after the clamp.
    e * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_poly_matches_libm_over_the_range() {
        for i in -870..=880 {
            let x = i as f32 * 0.1;
            let (got, want) = (exp_poly(x) as f64, (x as f64).exp());
            assert!(((got - want) / want).abs() < 5e-7, "e^{x}: {got} vs {want}");
        }
    }
}
