//! The 8-lane vector the fused ops' loops (attention, the libm-free GELU, the row decoder's
//! products and attention) are written in,
//! behind one trait with two implementations: AVX2 registers (`pulp`'s `V3` token, where
//! the CPU has them) and plain arrays (every other machine). Where the CPU has AVX-512, the
//! row decoder's products alone take its 16-float vectors (`ops::matvec`, [`Lanes::v4`]).
//!
//! Why explicit vectors: written over `[f32; 8]` arrays and left to the compiler, the
//! attention's loops were vectorised along the wrong axis where a loop over whole lanes
//! looked countable — eight scalar loads gathered into each vector — and the GELU's ran
//! at SSE2 width (BENCHMARKS.md, session 18).
//! Both implementations compute each lane with the same f32 operations as the scalar code
//! (`exp` is [`exp_poly`] lane by lane), so which one runs changes no bit of a result, for
//! any input without NaN (AVX2's `max` and `min` return their second operand at a NaN).

use crate::model::ops::exp_poly;

/// Eight floats of one row.
pub(crate) type Lane = [f32; 8];

/// The vector operations of the fused ops' loops.
pub(crate) trait Lanes: Copy {
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    fn load(self, a: &Lane) -> Self::V;
    fn array(self, v: Self::V) -> Lane;
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    /// [`exp_poly`] of every lane.
    fn exp(self, x: Self::V) -> Self::V;
    /// `a · b + c` rounded once (a fused multiply-add, the bits of `f32::mul_add`).
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;

    /// AVX-512's token where this unit runs inside `pulp`'s AVX-512 dispatch: the row
    /// products then take 16-float vectors (`ops::matvec`), the same FMA chains. `None`
    /// elsewhere.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn v4(self) -> Option<pulp::x86::V4> {
        None
    }

    /// `acc + a · b`, the multiply rounded before the add (no fused multiply-add, so the
    /// bits equal the scalar `acc += a * b`).
    #[inline(always)]
    fn mul_acc(self, acc: Self::V, a: Self::V, b: Self::V) -> Self::V {
        self.add(acc, self.mul(a, b))
    }
}

/// `a · b` in a fixed order: 8 interleaved partial sums (`acc + a·b`, no fused multiply-add),
/// those summed in lane order, then the tail one by one. Depends only on the two slices, so
/// every caller (the fused attention, the row decoder's attention) gets the same bits.
#[inline(always)]
pub(crate) fn dot<L: Lanes>(l: L, a: &[f32], b: &[f32]) -> f32 {
    let ((ca, ra), (cb, rb)) = (a.as_chunks::<8>(), b.as_chunks::<8>());
    let mut acc = l.splat(0.0);
    for (x, y) in ca.iter().zip(cb) {
        acc = l.mul_acc(acc, l.load(x), l.load(y));
    }
    let mut r = l.array(acc).into_iter().sum::<f32>();
    for (&u, &v) in ra.iter().zip(rb) {
        r += u * v;
    }
    r
}

/// Plain arrays: the loops as scalar code, for machines without AVX2.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Lanes for Portable {
    type V = Lane;
    #[inline(always)]
    fn splat(self, x: f32) -> Lane {
        [x; 8]
    }
    #[inline(always)]
    fn load(self, a: &Lane) -> Lane {
        *a
    }
    #[inline(always)]
    fn array(self, v: Lane) -> Lane {
        v
    }
    #[inline(always)]
    fn add(self, a: Lane, b: Lane) -> Lane {
        std::array::from_fn(|l| a[l] + b[l])
    }
    #[inline(always)]
    fn sub(self, a: Lane, b: Lane) -> Lane {
        std::array::from_fn(|l| a[l] - b[l])
    }
    #[inline(always)]
    fn mul(self, a: Lane, b: Lane) -> Lane {
        std::array::from_fn(|l| a[l] * b[l])
    }
    #[inline(always)]
    fn max(self, a: Lane, b: Lane) -> Lane {
        std::array::from_fn(|l| a[l].max(b[l]))
    }
    #[inline(always)]
    fn div(self, a: Lane, b: Lane) -> Lane {
        std::array::from_fn(|l| a[l] / b[l])
    }
    #[inline(always)]
    fn exp(self, x: Lane) -> Lane {
        x.map(exp_poly)
    }
    #[inline(always)]
    fn fma(self, a: Lane, b: Lane, c: Lane) -> Lane {
        std::array::from_fn(|l| a[l].mul_add(b[l], c[l]))
    }
}

/// A kernel written once over [`Lanes`]: [`dispatch`] runs it with the implementation the
/// CPU has.
pub(crate) trait LanesFn {
    type Output;
    /// The kernel; implementations mark it `#[inline(always)]`, so it is compiled inside the
    /// function `pulp` compiled for the detected vector unit (a closure passed to pulp's
    /// `dispatch` is not inlined, and its loops would stay at the baseline's SSE2).
    fn run<L: Lanes>(self, l: L) -> Self::Output;
}

/// `pulp`'s runtime dispatch of a [`LanesFn`]: AVX2 registers where the CPU has them, plain
/// arrays elsewhere. The one place that picks the implementation.
pub(crate) fn dispatch<K: LanesFn>(arch: pulp::Arch, k: K) -> K::Output {
    arch.dispatch(Dispatch(k))
}

struct Dispatch<K>(K);

impl<K: LanesFn> pulp::WithSimd for Dispatch<K> {
    type Output = K::Output;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> K::Output {
        #[cfg(target_arch = "x86_64")]
        {
            if let Some(v4) = pulp::x86::V4::try_new() {
                return self.0.run(Avx2(*v4, Some(v4)));
            }
            if let Some(v3) = pulp::x86::V3::try_new() {
                return self.0.run(Avx2(v3, None));
            }
        }
        self.0.run(Portable)
    }
}

/// Runs a test kernel on plain arrays and, where the CPU has them, on AVX2 registers and
/// with AVX-512's products (the implementations every bit test covers).
#[cfg(test)]
pub(crate) fn on_every_unit<K: LanesFn<Output = ()> + Clone>(k: K) {
    k.clone().run(Portable);
    #[cfg(target_arch = "x86_64")]
    {
        if let Some(v3) = pulp::x86::V3::try_new() {
            k.clone().run(Avx2(v3, None));
        }
        if let Some(v4) = pulp::x86::V4::try_new() {
            k.run(Avx2(*v4, Some(v4)));
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use avx::Avx2;

#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{Lane, Lanes};
    use crate::model::ops::ROUND_SHIFT;
    use pulp::x86::{V3, V4};
    use pulp::{f32x8, i32x8};

    /// AVX2 registers through `pulp`'s safe `V3` wrappers; the caller runs inside a function
    /// compiled for AVX2 (the kernels' `pulp` dispatch), so every operation inlines. With
    /// AVX-512's token where the CPU has it (the row products' 16-float vectors, [`Lanes::v4`]).
    #[derive(Clone, Copy)]
    pub(crate) struct Avx2(pub V3, pub Option<V4>);

    impl Lanes for Avx2 {
        type V = f32x8;
        #[inline(always)]
        fn v4(self) -> Option<V4> {
            self.1
        }
        #[inline(always)]
        fn splat(self, x: f32) -> f32x8 {
            self.0.splat_f32x8(x)
        }
        #[inline(always)]
        fn load(self, a: &Lane) -> f32x8 {
            pulp::cast(*a)
        }
        #[inline(always)]
        fn array(self, v: f32x8) -> Lane {
            pulp::cast(v)
        }
        #[inline(always)]
        fn add(self, a: f32x8, b: f32x8) -> f32x8 {
            self.0.add_f32x8(a, b)
        }
        #[inline(always)]
        fn sub(self, a: f32x8, b: f32x8) -> f32x8 {
            self.0.sub_f32x8(a, b)
        }
        #[inline(always)]
        fn mul(self, a: f32x8, b: f32x8) -> f32x8 {
            self.0.mul_f32x8(a, b)
        }
        #[inline(always)]
        fn max(self, a: f32x8, b: f32x8) -> f32x8 {
            self.0.max_f32x8(a, b)
        }
        #[inline(always)]
        fn div(self, a: f32x8, b: f32x8) -> f32x8 {
            self.0.div_f32x8(a, b)
        }
        #[inline(always)]
        fn fma(self, a: f32x8, b: f32x8, c: f32x8) -> f32x8 {
            self.0.mul_add_f32x8(a, b, c)
        }
        /// [`super::exp_poly`]'s operations in its order, on eight lanes.
        #[inline(always)]
        fn exp(self, x: f32x8) -> f32x8 {
            let s = self.0;
            let c = |v: f32| s.splat_f32x8(v);
            let x = s.min_f32x8(s.max_f32x8(x, c(-87.0)), c(88.0));
            let n = s.sub_f32x8(
                s.add_f32x8(s.mul_f32x8(x, c(std::f32::consts::LOG2_E)), c(ROUND_SHIFT)),
                c(ROUND_SHIFT),
            );
            let r = s.sub_f32x8(
                s.sub_f32x8(x, s.mul_f32x8(n, c(0.693_359_4))),
                s.mul_f32x8(n, c(-2.121_944_4e-4)),
            );
            let step = |p: f32x8, k: f32| s.add_f32x8(s.mul_f32x8(p, r), c(k));
            let p = step(c(1.987_569_1e-4), 1.398_199_9e-3);
            let p = step(p, 8.333_452e-3);
            let p = step(p, 4.166_579_6e-2);
            let p = step(p, 1.666_666_5e-1);
            let p = step(p, 0.5);
            let e = s.add_f32x8(s.add_f32x8(s.mul_f32x8(s.mul_f32x8(p, r), r), r), c(1.0));
            let bits: i32x8 = s.shl_const_i32x8::<23>(
                s.wrapping_add_i32x8(s.convert_f32x8_to_i32x8(n), s.splat_i32x8(127)),
            );
            s.mul_f32x8(e, pulp::cast(bits))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every lane operation gives the portable version's bits, `exp` across its range.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_lanes_give_the_bits_of_the_portable_ones() {
        let Some(v3) = pulp::x86::V3::try_new() else {
            return;
        };
        let (a, p) = (Avx2(v3, None), Portable);
        let xs: Vec<f32> = (-1000..1000).map(|i| i as f32 * 0.11 + 0.003).collect();
        for w in xs.chunks_exact(16) {
            let (x, y): (Lane, Lane) = (
                std::array::from_fn(|l| w[l]),
                std::array::from_fn(|l| w[8 + l] * 0.37),
            );
            let bits = |v: Lane| v.map(f32::to_bits);
            let (ax, ay, px, py) = (a.load(&x), a.load(&y), p.load(&x), p.load(&y));
            assert_eq!(bits(a.array(a.exp(ax))), bits(p.exp(px)));
            assert_eq!(
                bits(a.array(a.mul_acc(ax, ay, ax))),
                bits(p.mul_acc(px, py, px))
            );
            assert_eq!(bits(a.array(a.fma(ax, ay, ay))), bits(p.fma(px, py, py)));
            assert_eq!(bits(a.array(a.sub(ax, ay))), bits(p.sub(px, py)));
            assert_eq!(bits(a.array(a.max(ax, ay))), bits(p.max(px, py)));
            assert_eq!(bits(a.array(a.div(ax, ay))), bits(p.div(px, py)));
            assert_eq!(bits(a.array(a.splat(w[3]))), bits(p.splat(w[3])));
        }
    }
}
