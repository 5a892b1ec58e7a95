//! One differentiable elementwise op for any [`UnaryFn`] (its value and its gradient at
//! one element): the forward and the backward are a single pass each, in parallel
//! chunks for large tensors, monomorphised per function so each loop inlines it (and the
//! compiler can vectorise it where the function has no libm call). Both GELUs are
//! [`UnaryFn`]s.

use std::marker::PhantomData;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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
}

/// `out[i] = f(a[i], b[i])` chunk by chunk, in parallel for large tensors; element by
/// element, so the values do not depend on the split.
fn zip_map(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync + Send) -> Vec<f32> {
    let mut out = vec![0.0f32; a.len()];
    let run = |(o, (a, b)): (&mut [f32], (&[f32], &[f32]))| {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = f(a, b);
        }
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
        let out = zip_map(x, x, |v, _| F::value(v));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(arg.apply_op2_no_bwd(&g, &UnaryBwd::<F>(PhantomData))?))
    }
}

struct UnaryBwd<F>(PhantomData<F>);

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
        Ok((CpuStorage::F32(zip_map(x, g, F::grad)), l1.shape().clone()))
    }
}

/// `F` applied to every element of `x`, differentiable.
pub(crate) fn unary<F: UnaryFn>(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Unary::<F>(PhantomData))
}
