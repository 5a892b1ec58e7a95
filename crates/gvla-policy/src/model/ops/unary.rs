//! One differentiable elementwise op for any [`UnaryFn`] (its value and its gradient at
//! one element, and optionally on eight lanes at once): the forward and the backward are
//! a single pass each, in parallel chunks for large tensors, monomorphised per function so
//! each loop inlines it. A function with lane versions (the libm-free GELU) runs them in
//! AVX2 registers where the CPU has them (`lanes`: the same bits as the scalar version);
//! the rest run element by element. Both GELUs are [`UnaryFn`]s.

use std::marker::PhantomData;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::lanes::{dispatch, Lanes, LanesFn};
use super::{contiguous_f32, PAR_MIN_ELEMS};

/// Elements per parallel chunk (long enough for the vector loop, short enough to balance).
const CHUNK: usize = 4096;

/// An elementwise function and its derivative.
pub(crate) trait UnaryFn: Send + Sync + 'static {
    const NAME: &'static str;
    const BWD_NAME: &'static str;
    fn value(x: f32) -> f32;
    /// `g · f′(x)`.
    fn grad(x: f32, g: f32) -> f32;

    /// [`Self::value`] on eight lanes; it must give the scalar version's bits.
    #[inline(always)]
    fn value_lanes<L: Lanes>(l: L, x: L::V) -> L::V {
        l.load(&l.array(x).map(Self::value))
    }

    /// [`Self::grad`] on eight lanes; it must give the scalar version's bits.
    #[inline(always)]
    fn grad_lanes<L: Lanes>(l: L, x: L::V, g: L::V) -> L::V {
        let (x, g) = (l.array(x), l.array(g));
        l.load(&std::array::from_fn(|i| Self::grad(x[i], g[i])))
    }
}

/// What a pass computes: the value, the gradient, or the gradient as candle's graph
/// accumulates it on both sides (`0 + g` in, `0 + grad` out: a `-0.0` becomes `+0.0`, as
/// where each gradient is added into a zero-filled buffer), for fused ops that keep the
/// graph's bits without its buffers (`ops::mlp`).
#[derive(Clone, Copy)]
pub(super) enum Pass {
    Value,
    Grad,
    GradAccumulated,
}

/// `out[i] = F(a[i], b[i])` on whole lanes, then the remainder element by element.
#[inline(always)]
fn lanes_pass<F: UnaryFn, L: Lanes>(l: L, pass: Pass, o: &mut [f32], a: &[f32], b: &[f32]) {
    let (oc, orest) = o.as_chunks_mut::<8>();
    let (ac, arest) = a.as_chunks::<8>();
    let (bc, brest) = b.as_chunks::<8>();
    for ((o, a), b) in oc.iter_mut().zip(ac).zip(bc) {
        let v = match pass {
            Pass::Value => F::value_lanes(l, l.load(a)),
            Pass::Grad => F::grad_lanes(l, l.load(a), l.load(b)),
            Pass::GradAccumulated => {
                let zero = l.splat(0.0);
                let g = l.add(zero, l.load(b));
                l.add(zero, F::grad_lanes(l, l.load(a), g))
            }
        };
        *o = l.array(v);
    }
    for ((o, &a), &b) in orest.iter_mut().zip(arest).zip(brest) {
        *o = match pass {
            Pass::Value => F::value(a),
            Pass::Grad => F::grad(a, b),
            Pass::GradAccumulated => 0.0 + F::grad(a, 0.0 + b),
        };
    }
}

/// [`lanes_pass`] as a [`LanesFn`].
struct LanesKernel<'a, F> {
    pass: Pass,
    o: &'a mut [f32],
    a: &'a [f32],
    b: &'a [f32],
    f: PhantomData<F>,
}

impl<F: UnaryFn> LanesFn for LanesKernel<'_, F> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        lanes_pass::<F, L>(l, self.pass, self.o, self.a, self.b);
    }
}

/// One pass of `F` over `a` (and `b` for the gradient), in parallel chunks for large
/// tensors; every element's value is its own, so the split changes no bit.
pub(super) fn pass<F: UnaryFn>(pass: Pass, a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0f32; a.len()];
    let arch = pulp::Arch::new();
    let run = |(o, (a, b)): (&mut [f32], (&[f32], &[f32]))| {
        dispatch(
            arch,
            LanesKernel::<F> {
                pass,
                o,
                a,
                b,
                f: PhantomData,
            },
        );
    };
    if a.len() >= PAR_MIN_ELEMS {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(run);
    } else {
        run((&mut out, (a, b)));
    }
    out
}

struct Unary<F>(PhantomData<F>);

impl<F: UnaryFn> CustomOp1 for Unary<F> {
    fn name(&self) -> &'static str {
        F::NAME
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, F::NAME)?;
        let out = pass::<F>(Pass::Value, x, x);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(arg.apply_op2_no_bwd(
            &g,
            &UnaryBwd::<F>(Pass::Grad, PhantomData),
        )?))
    }
}

/// `g · F′(x)` elementwise, as [`Pass`] says (the gradient, or as the graph accumulates it).
struct UnaryBwd<F>(Pass, PhantomData<F>);

impl<F: UnaryFn> CustomOp2 for UnaryBwd<F> {
    fn name(&self) -> &'static str {
        F::BWD_NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, F::BWD_NAME)?;
        let g = contiguous_f32(s2, l2, F::BWD_NAME)?;
        if x.len() != g.len() {
            candle_core::bail!("{}: {} inputs, {} gradients", F::BWD_NAME, x.len(), g.len());
        }
        Ok((CpuStorage::F32(pass::<F>(self.0, x, g)), l1.shape().clone()))
    }
}

/// `0 + F′(x) · (0 + g)` elementwise, not differentiable: `F`'s gradient as candle's graph
/// accumulates it ([`Pass::GradAccumulated`]).
pub(super) fn grad_accumulated<F: UnaryFn>(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2_no_bwd(
        &g.contiguous()?,
        &UnaryBwd::<F>(Pass::GradAccumulated, PhantomData),
    )
}

/// `F` applied to every element of `x`, differentiable.
pub(crate) fn unary<F: UnaryFn>(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Unary::<F>(PhantomData))
}
