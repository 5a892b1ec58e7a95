//! GELU (tanh approximation) without libm: `x·½(1 + tanh u) = x / (1 + e^{−2u})` with the
//! branch-free polynomial `e^x` of `ops/exp.rs`, so the element loops auto-vectorise. The exact [`super::gelu`] keeps candle's scalar `tanhf`/`powf` to stay
//! bit-identical to candle, and those libm calls were 45 % of a one-thread training step
//! (BENCHMARKS.md, "Where the time goes"). Values and gradients differ from the exact
//! op by a few f32 ulps (tests below); a model trained with one variant is run with the
//! same one (`ModelConfig::fast_gelu`).

use candle_core::{Result, Tensor};

use super::lanes::Lanes;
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

/// [`inner`] on eight lanes, the same operations in the same order.
#[inline(always)]
fn inner_lanes<L: Lanes>(l: L, x: L::V) -> (L::V, L::V) {
    let (c, one) = (l.splat(SQRT_TWO_OVER_PI_F32), l.splat(1.0));
    let x2 = l.mul(x, x);
    let u = l.mul(l.mul(c, x), l.add(one, l.mul(l.splat(0.044715), x2)));
    let du = l.mul(c, l.add(one, l.mul(l.splat(3.0 * 0.044715), x2)));
    (u, du)
}

/// [`half_one_plus_tanh`] on eight lanes.
#[inline(always)]
fn half_one_plus_tanh_lanes<L: Lanes>(l: L, u: L::V) -> L::V {
    let one = l.splat(1.0);
    l.div(one, l.add(one, l.exp(l.mul(l.splat(-2.0), u))))
}

/// The libm-free GELU as an elementwise op.
pub(super) struct FastGelu;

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

    #[inline(always)]
    fn value_lanes<L: Lanes>(l: L, x: L::V) -> L::V {
        l.mul(x, half_one_plus_tanh_lanes(l, inner_lanes(l, x).0))
    }

    #[inline(always)]
    fn grad_lanes<L: Lanes>(l: L, x: L::V, g: L::V) -> L::V {
        let (u, du) = inner_lanes(l, x);
        let s = half_one_plus_tanh_lanes(l, u);
        let two_x_s = l.mul(l.mul(l.splat(2.0), x), s);
        let slope = l.mul(l.mul(two_x_s, l.sub(l.splat(1.0), s)), du);
        l.mul(g, l.add(s, slope))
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

    /// The lane versions give the scalar versions' bits, on plain arrays and in AVX2
    /// registers (where the CPU has them), across the grid and its saturated tails.
    #[test]
    fn lane_versions_give_the_scalar_bits() {
        fn check<L: Lanes>(l: L, xs: &[f32]) {
            for w in xs.chunks_exact(8) {
                let a: [f32; 8] = std::array::from_fn(|i| w[i]);
                let g: [f32; 8] = std::array::from_fn(|i| 0.5 - i as f32 * 0.3);
                let v = l.array(FastGelu::value_lanes(l, l.load(&a)));
                let d = l.array(FastGelu::grad_lanes(l, l.load(&a), l.load(&g)));
                for i in 0..8 {
                    assert_eq!(
                        v[i].to_bits(),
                        FastGelu::value(a[i]).to_bits(),
                        "at {}",
                        a[i]
                    );
                    assert_eq!(
                        d[i].to_bits(),
                        FastGelu::grad(a[i], g[i]).to_bits(),
                        "at {}",
                        a[i]
                    );
                }
            }
        }
        let xs = grid();
        check(crate::model::ops::lanes::Portable, &xs);
        #[cfg(target_arch = "x86_64")]
        if let Some(v3) = pulp::x86::V3::try_new() {
            check(crate::model::ops::lanes::Avx2(v3, None), &xs);
        }
    }
}
