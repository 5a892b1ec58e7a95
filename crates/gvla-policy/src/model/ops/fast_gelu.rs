//! GELU (tanh approximation) without libm: `x·½(1 + tanh u) = x / (1 + e^{−2u})` with the
//! branch-free polynomial `e^x` of `ops/exp.rs`, so the element loops auto-vectorise. The exact [`super::gelu`] keeps candle's scalar `tanhf`/`powf` to stay
//! bit-identical to candle, and those libm calls were 45 % of a one-thread training step
//! (BENCHMARKS.md, "Where the time goes"). Values and gradients differ from the exact
//! op by a few f32 ulps (tests below); a model trained with one variant is run with the
//! same one (`ModelConfig::fast_gelu`).

use candle_core::{Result, Tensor};

use super::{exp_poly, unary, UnaryFn, SQRT_TWO_OVER_PI_F32};

/// (the tanh argument u, du/dx) at x.
#[inline(always)]
fn inner(x: f32) -> (f32, f32) {
    let x2 = x * x;
    (
        SQRT_TWO_OVER_PI_F32 * x * (1.0 + 0.044715 * x2),
        SQRT_TWO_OVER_PI_F32 * (1.0 + 3.0 * 0.044715 * x2),
    )
}

/// ½(1 + tanh u) = σ(2u), as one division: no `1 + t` cancellation in the negative tail
/// (where the exact op's `1 + tanhf(u)` rounds to 0 before the product with x).
#[inline(always)]
fn half_one_plus_tanh(u: f32) -> f32 {
    1.0 / (1.0 + exp_poly(-2.0 * u))
}

/// The libm-free GELU as an elementwise op.
struct FastGelu;

impl UnaryFn for FastGelu {
    const NAME: &'static str = "gvla-fast-gelu";
    const BWD_NAME: &'static str = "gvla-fast-gelu-bwd";

    #[inline(always)]
    fn value(x: f32) -> f32 {
        x * half_one_plus_tanh(inner(x).0)
    }

    /// d/dx [x·σ(2u)] = σ + 2x·σ(1 − σ)·u′ (= ½(1 + t) + ½x(1 − t²)u′ with t = tanh u).
    #[inline(always)]
    fn grad(x: f32, g: f32) -> f32 {
        let (u, du) = inner(x);
        let s = half_one_plus_tanh(u);
        g * (s + 2.0 * x * s * (1.0 - s) * du)
    }
}

/// [`fast_gelu`] at one element (the row decoder's step).
#[inline(always)]
pub(crate) fn fast_gelu_value(x: f32) -> f32 {
    FastGelu::value(x)
}

/// GELU (tanh approximation) through the polynomial `e^x`, differentiable (module docs).
pub fn fast_gelu(x: &Tensor) -> Result<Tensor> {
    unary::<FastGelu>(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::PAR_MIN_ELEMS;
    use candle_core::{Device, Var};

    fn grid() -> Vec<f32> {
        // Dense near 0, out to the saturated tails, and the clamp's edges.
        let mut v: Vec<f32> = (-4000..=4000).map(|i| i as f32 * 0.0025).collect();
        v.extend([
            -100.0, -45.0, -20.0, -9.0, 9.0, 20.0, 45.0, 100.0, 0.0, -0.0,
        ]);
        v
    }

    #[test]
    fn value_and_gradient_match_the_exact_op() {
        let xs = grid();
        let dev = Device::Cpu;
        let x = Var::from_vec(xs.clone(), xs.len(), &dev).unwrap();
        // A non-uniform upstream gradient, so the backward's product is checked too.
        let w: Vec<f32> = (0..xs.len()).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let w = Tensor::from_vec(w, xs.len(), &dev).unwrap();
        let run = |f: &dyn Fn(&Tensor) -> Result<Tensor>| {
            let y = f(x.as_tensor()).unwrap();
            let g = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
            (y.to_vec1::<f32>().unwrap(), g)
        };
        let (fy, fg) = run(&|t| fast_gelu(t));
        let (ey, eg) = run(&|t| super::super::gelu(t));
        for i in 0..xs.len() {
            // A few ulps of 1 × |x|: the exact op's own rounding of `1 + tanhf(u)`.
            let tol = 4e-7 * (1.0 + xs[i].abs());
            assert!(
                (fy[i] - ey[i]).abs() <= tol,
                "value at {}: {} vs {}",
                xs[i],
                fy[i],
                ey[i]
            );
            let tol = 3e-6 * (1.0 + xs[i].abs());
            assert!(
                (fg[i] - eg[i]).abs() <= tol,
                "grad at {}: {} vs {}",
                xs[i],
                fg[i],
                eg[i]
            );
        }
    }

    #[test]
    fn gradient_matches_central_differences_in_f64() {
        // The analytic derivative of the tanh GELU, against f64 finite differences of the
        // same formula: the backward's algebra, independent of either f32 kernel.
        let gelu64 = |x: f64| {
            let c = (2.0 / std::f64::consts::PI).sqrt();
            0.5 * x * (1.0 + (c * (x + 0.044715 * x * x * x)).tanh())
        };
        for &x in &grid() {
            if x.abs() > 20.0 {
                continue;
            }
            let h = 1e-4;
            let fd = (gelu64(x as f64 + h) - gelu64(x as f64 - h)) / (2.0 * h);
            let got = FastGelu::grad(x, 1.0) as f64;
            assert!((got - fd).abs() < 3e-6, "x {x}: {got} vs {fd}");
            let v = FastGelu::value(x) as f64;
            let want = gelu64(x as f64);
            assert!(
                (v - want).abs() < 3e-7 * (1.0 + want.abs()),
                "x {x}: {v} vs {want}"
            );
        }
    }

    #[test]
    fn parallel_and_serial_paths_agree_bit_for_bit() {
        let n = PAR_MIN_ELEMS + 123;
        let xs: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() * 6.0).collect();
        let big = Tensor::from_vec(xs.clone(), n, &Device::Cpu).unwrap();
        let par = fast_gelu(&big).unwrap().to_vec1::<f32>().unwrap();
        for (i, &x) in xs.iter().enumerate() {
            assert_eq!(par[i].to_bits(), FastGelu::value(x).to_bits());
        }
    }
}
