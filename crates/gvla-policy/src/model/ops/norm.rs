//! Layer norm over the last dimension, forward and backward as candle custom ops: without
//! affine parameters ([`layer_norm`]) and with a gain ([`layer_norm_gain`], the micro VLA's
//! and the verbalizer's pre-norms).
//!
//! Why the gain inside the op: `layer_norm(x).broadcast_mul(g)` leaves the gain's gradient
//! to candle's broadcast backward, a sum of `[B, T, d]` over its two leading dimensions in
//! candle's strided reduction — 9 % of a training step at the full preset (BENCHMARKS.md,
//! session 14). Here it is one pass over the rows. The forward is the same f32 operations in
//! the same order as the composed pair (normalise, then multiply by the gain), and so is the
//! input's gradient (the gain times the incoming gradient, then the affine-free backward);
//! only the gain's gradient sums in another order.
//!
//! The loops run eight rows per vector (`kernel.rs`, which says why), in tasks of
//! [`TASK_ROWS`] rows.

use super::lanes::{self, Lanes, LanesFn};
use super::{contiguous_f32, last_dim, map_rows};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

mod kernel;
pub(crate) use kernel::norm_rows;

struct LayerNorm {
    eps: f32,
}

/// Rows per parallel task.
const TASK_ROWS: usize = 64;

/// [`kernel::norm_rows`] as a [`LanesFn`].
struct Norm<'a> {
    x: &'a [f32],
    d: usize,
    eps: f32,
    gain: Option<&'a [f32]>,
    out: &'a mut [f32],
}

impl LanesFn for Norm<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        norm_rows(l, self.x, self.d, self.eps, self.gain, self.out);
    }
}

/// [`kernel::backward`] as a [`LanesFn`].
struct Backward<'a> {
    x: &'a [f32],
    g: &'a [f32],
    d: usize,
    eps: f32,
    out: &'a mut [f32],
}

impl LanesFn for Backward<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        kernel::backward(l, self.x, self.g, self.d, self.eps, self.out);
    }
}

/// [`kernel::gain_grad`] as a [`LanesFn`].
struct Gain<'a> {
    x: &'a [f32],
    g: &'a [f32],
    d: usize,
    eps: f32,
}

impl LanesFn for Gain<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) -> Vec<f32> {
        kernel::gain_grad(l, self.x, self.g, self.d, self.eps)
    }
}

/// `layer_norm(x)` (times `gain` where given) over rows of `d`, [`TASK_ROWS`] rows per task.
pub(super) fn norm_all(x: &[f32], d: usize, eps: f32, gain: Option<&[f32]>) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    let arch = pulp::Arch::new();
    map_rows(&mut out, TASK_ROWS * d, |i, rows| {
        let x = &x[i * TASK_ROWS * d..][..rows.len()];
        lanes::dispatch(
            arch,
            Norm {
                x,
                d,
                eps,
                gain,
                out: rows,
            },
        );
    });
    out
}

/// The affine-free backward over rows of `d`: the gradient of `x` from the gradient `g`
/// of the normalised rows, [`TASK_ROWS`] rows per task.
pub(super) fn norm_grad_all(x: &[f32], g: &[f32], d: usize, eps: f32) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    let arch = pulp::Arch::new();
    map_rows(&mut out, TASK_ROWS * d, |i, rows| {
        let span = i * TASK_ROWS * d..i * TASK_ROWS * d + rows.len();
        let (x, g) = (&x[span.clone()], &g[span]);
        lanes::dispatch(
            arch,
            Backward {
                x,
                g,
                d,
                eps,
                out: rows,
            },
        );
    });
    out
}

/// The gain's gradient `Σ_rows g ⊙ y` over rows of `d`, summed as [`GainGrad`] says.
pub(super) fn gain_grad_all(x: &[f32], g: &[f32], d: usize, eps: f32) -> Vec<f32> {
    lanes::dispatch(pulp::Arch::new(), Gain { x, g, d, eps })
}

impl CustomOp1 for LayerNorm {
    fn name(&self) -> &'static str {
        "gvla-layer-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let d = last_dim(l)?;
        let out = norm_all(x, d, self.eps, None);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        let x = arg.contiguous()?;
        Ok(Some(
            x.apply_op2_no_bwd(&g, &LayerNormBwd { eps: self.eps })?,
        ))
    }
}

/// dx = rstd · (g − mean(g) − y · mean(g ⊙ y)) per row, y the normalised input.
struct LayerNormBwd {
    eps: f32,
}

impl CustomOp2 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "gvla-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, self.name())?;
        let g = contiguous_f32(s2, l2, self.name())?;
        let d = last_dim(l1)?;
        if g.len() != x.len() {
            candle_core::bail!(
                "{}: gradient of {} for {} inputs",
                self.name(),
                g.len(),
                x.len()
            );
        }
        let out = norm_grad_all(x, g, d, self.eps);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Layer norm over the last dimension without affine parameters, differentiable.
pub fn layer_norm(x: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op1(LayerNorm { eps })
}

/// Layer norm over the last dimension times a gain `g [d]`, differentiable in both
/// (module doc).
pub fn layer_norm_gain(x: &Tensor, gain: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&gain.contiguous()?, LayerNormGain { eps })
}

struct LayerNormGain {
    eps: f32,
}

impl CustomOp2 for LayerNormGain {
    fn name(&self) -> &'static str {
        "gvla-layer-norm-gain"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, self.name())?;
        let g = contiguous_f32(s2, l2, self.name())?;
        let d = last_dim(l1)?;
        if g.len() != d {
            candle_core::bail!("{}: gain of {} for rows of {d}", self.name(), g.len());
        }
        let out = norm_all(x, d, self.eps, Some(g));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gain: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let x = x.contiguous()?;
        let dn = grad.broadcast_mul(gain)?;
        let dx = x.apply_op2_no_bwd(&dn, &LayerNormBwd { eps: self.eps })?;
        let dg = x.apply_op2_no_bwd(&grad, &GainGrad { eps: self.eps })?;
        Ok((Some(dx), Some(dg)))
    }
}

/// The gain's gradient `Σ_rows g ⊙ y`, y the normalised input; rows summed in order on one
/// thread (deterministic, and `d` floats of state).
struct GainGrad {
    eps: f32,
}

impl CustomOp2 for GainGrad {
    fn name(&self) -> &'static str {
        "gvla-layer-norm-gain-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, self.name())?;
        let g = contiguous_f32(s2, l2, self.name())?;
        let d = last_dim(l1)?;
        let acc = gain_grad_all(x, g, d, self.eps);
        Ok((CpuStorage::F32(acc), Shape::from(d)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::tests::{bits, max_abs_diff};
    use candle_core::{Device, Var};

    /// The gain inside the op against `layer_norm(x) · g` from candle ops: the forward in
    /// every bit, the input's gradient in every bit, the gain's within summation rounding.
    #[test]
    fn the_gain_op_matches_the_composed_pair() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 2.0, (3, 7, 19), &dev).unwrap()).unwrap();
        let g = Var::from_tensor(&Tensor::randn(1f32, 0.5, 19, &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 7, 19), &dev).unwrap();
        let fused = layer_norm_gain(x.as_tensor(), g.as_tensor(), 1e-5).unwrap();
        let composed = layer_norm(x.as_tensor(), 1e-5)
            .unwrap()
            .broadcast_mul(g.as_tensor())
            .unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|f| f.to_bits()).collect()
        };
        assert_eq!(bits(&fused), bits(&composed));
        let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gc = (composed * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_eq!(bits(gf.get(&x).unwrap()), bits(gc.get(&x).unwrap()));
        let (dgf, dgc) = (gf.get(&g).unwrap(), gc.get(&g).unwrap());
        assert_eq!(dgf.dims(), &[19]);
        let d = max_abs_diff(dgf, dgc);
        let scale = max_abs_diff(dgc, &dgc.zeros_like().unwrap());
        assert!(
            scale > 0.1 && d < 1e-5 * scale,
            "gain gradient off by {d} of {scale}"
        );
    }

    /// The per-row loops these ops replaced (session 18's), verbatim in their arithmetic:
    /// forward, input gradient and gain gradient.
    fn reference(x: &[f32], g: &[f32], gain: &[f32], d: usize, eps: f32) -> [Vec<f32>; 3] {
        let stats = |xr: &[f32]| {
            let n = xr.len() as f32;
            let mean = xr.iter().sum::<f32>() / n;
            let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
            (mean, 1.0 / (var + eps).sqrt())
        };
        let (mut y, mut dx, mut dg) = (Vec::new(), Vec::new(), vec![0f32; d]);
        for (xr, gr) in x.chunks_exact(d).zip(g.chunks_exact(d)) {
            let (mean, rstd) = stats(xr);
            let yr: Vec<f32> = xr.iter().map(|&v| (v - mean) * rstd).collect();
            y.extend(yr.iter().zip(gain).map(|(v, &k)| v * k));
            let (mut gm, mut gym) = (0f32, 0f32);
            for (&xv, &gv) in xr.iter().zip(gr) {
                gm += gv;
                gym += gv * (xv - mean) * rstd;
            }
            let (gm, gym) = (gm / d as f32, gym / d as f32);
            for (&xv, &gv) in xr.iter().zip(gr) {
                let yv = (xv - mean) * rstd;
                dx.push(rstd * (gv - gm - yv * gym));
            }
            for ((a, &yv), &gv) in dg.iter_mut().zip(&yr).zip(gr) {
                *a += gv * yv;
            }
        }
        [y, dx, dg]
    }

    /// Forward, input gradient (of the affine-free norm) and gain gradient in every bit of
    /// the per-row loops, for row counts off the group size, rows of zeros of either sign,
    /// and enough rows to split over threads.
    #[test]
    fn grouped_rows_give_the_bits_of_the_per_row_loops() {
        let dev = Device::Cpu;
        for (rows, d) in [(1, 5), (19, 7), (8, 96), (700, 96)] {
            let val = |i: usize, m: usize| ((i * m) % 29) as f32 * 0.31 - 4.2;
            let mut x: Vec<f32> = (0..rows * d).map(|i| val(i, 7)).collect();
            x[..d].fill(-0.0);
            if rows > 2 {
                x[d..2 * d].fill(0.0);
            }
            let g: Vec<f32> = (0..rows * d).map(|i| val(i, 5)).collect();
            let gain: Vec<f32> = (0..d).map(|i| val(i, 3)).collect();
            let [y, dx, dg] = reference(&x, &g, &gain, d, 1e-5);
            let t = |v: &[f32], shape: &[usize]| Tensor::from_slice(v, shape, &dev).unwrap();
            let (xt, gt) = (t(&x, &[rows, d]), t(&g, &[rows, d]));
            let raw = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            let fwd = layer_norm_gain(&xt, &t(&gain, &[d]), 1e-5).unwrap();
            assert_eq!(bits(&fwd), raw(&y), "forward, {rows} rows of {d}");
            let bwd = xt
                .apply_op2_no_bwd(&gt, &LayerNormBwd { eps: 1e-5 })
                .unwrap();
            assert_eq!(bits(&bwd), raw(&dx), "input gradient, {rows} rows of {d}");
            let ggr = xt.apply_op2_no_bwd(&gt, &GainGrad { eps: 1e-5 }).unwrap();
            assert_eq!(bits(&ggr), raw(&dg), "gain gradient, {rows} rows of {d}");
        }
    }

    #[test]
    fn a_gain_of_another_width_is_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap();
        let g = Tensor::ones(4, candle_core::DType::F32, &dev).unwrap();
        assert!(layer_norm_gain(&x, &g, 1e-5).is_err());
    }
}
