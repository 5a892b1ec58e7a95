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

use super::{contiguous_f32, last_dim, map_rows};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

struct LayerNorm {
    eps: f32,
}

fn row_stats(xr: &[f32], eps: f32) -> (f32, f32) {
    let n = xr.len() as f32;
    let mean = xr.iter().sum::<f32>() / n;
    let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// One row of [`layer_norm`]: `out = (x − mean) · rstd` (the row decoder's step runs it too).
#[inline(always)]
pub(crate) fn layer_norm_row(xr: &[f32], eps: f32, out: &mut [f32]) {
    let (mean, rstd) = row_stats(xr, eps);
    for (o, &v) in out.iter_mut().zip(xr) {
        *o = (v - mean) * rstd;
    }
}

impl CustomOp1 for LayerNorm {
    fn name(&self) -> &'static str {
        "gvla-layer-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let d = last_dim(l)?;
        let mut out = vec![0f32; x.len()];
        map_rows(&mut out, d, |i, row| {
            layer_norm_row(&x[i * d..(i + 1) * d], self.eps, row);
        });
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
        let n = d as f32;
        let mut out = vec![0f32; x.len()];
        map_rows(&mut out, d, |i, row| {
            let (xr, gr) = (&x[i * d..(i + 1) * d], &g[i * d..(i + 1) * d]);
            let (mean, rstd) = row_stats(xr, self.eps);
            let mut g_mean = 0f32;
            let mut gy_mean = 0f32;
            for (&xv, &gv) in xr.iter().zip(gr) {
                g_mean += gv;
                gy_mean += gv * (xv - mean) * rstd;
            }
            g_mean /= n;
            gy_mean /= n;
            for ((o, &xv), &gv) in row.iter_mut().zip(xr).zip(gr) {
                let y = (xv - mean) * rstd;
                *o = rstd * (gv - g_mean - y * gy_mean);
            }
        });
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
        let mut out = vec![0f32; x.len()];
        map_rows(&mut out, d, |i, row| {
            layer_norm_row(&x[i * d..(i + 1) * d], self.eps, row);
            row.iter_mut().zip(g).for_each(|(o, &gv)| *o *= gv);
        });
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
        let mut acc = vec![0f32; d];
        let mut y = vec![0f32; d];
        for (xr, gr) in x.chunks_exact(d).zip(g.chunks_exact(d)) {
            layer_norm_row(xr, self.eps, &mut y);
            for ((a, &yv), &gv) in acc.iter_mut().zip(&y).zip(gr) {
                *a += gv * yv;
            }
        }
        Ok((CpuStorage::F32(acc), Shape::from(d)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::tests::max_abs_diff;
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

    #[test]
    fn a_gain_of_another_width_is_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap();
        let g = Tensor::ones(4, candle_core::DType::F32, &dev).unwrap();
        assert!(layer_norm_gain(&x, &g, 1e-5).is_err());
    }
}
