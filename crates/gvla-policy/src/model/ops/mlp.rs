//! A block's MLP, `F(x W₁ᵀ) W₂ᵀ` on rows `x [N, d]`, as one differentiable candle op.
//!
//! Why: composed, the MLP is two matmul nodes and an elementwise node in candle's graph,
//! and the backward adds each gradient into a fresh zero-filled buffer before using it —
//! for the two `[N, 4d]` activations, two buffers of the layer's largest size, zeroed,
//! added into and thrown away per layer and step (the `memset` and binary-map frames of a
//! training step's profile, BENCHMARKS.md, session 18). Here the op keeps its two
//! activations (as the graph kept them) and its backward makes the three gradients
//! directly.
//!
//! **The graph's bits**: the forward calls the storage's matmul exactly as
//! `Tensor::matmul` does for `x.matmul(&w.t())` (same layouts, so the same kernel call),
//! and the backward makes candle's matmul backward's products in the same layouts
//! (`grad · (Wᵀ)ᵀ`, `xᵀ · grad`); where the graph added a gradient into zeros, `0 + g`
//! is kept inside the elementwise pass (`unary::Pass::GradAccumulated`: it turns a `-0.0`
//! into `+0.0` and changes nothing else). A test compares every bit of the value and the
//! three gradients with the composed ops.

use std::marker::PhantomData;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Device, Layout, Result, Shape, Tensor};

use super::unary::{grad_accumulated, pass, Pass, UnaryFn};
use super::{into_f32, ForBackward};

/// `F(x W₁ᵀ) W₂ᵀ` for `x [N, d]`, `w1 [h, d]`, `w2 [d, h]`, differentiable in all three.
pub(super) fn fused_mlp<F: UnaryFn>(x: &Tensor, w1: &Tensor, w2: &Tensor) -> Result<Tensor> {
    x.apply_op3(
        w1,
        w2,
        Mlp::<F> {
            saved: ForBackward::new(),
            f: PhantomData,
        },
    )
}

/// The op, holding the forward's pre-activation and activation for its backward.
struct Mlp<F> {
    saved: ForBackward<(Tensor, Tensor)>,
    f: PhantomData<F>,
}

impl<F: UnaryFn> CustomOp3 for Mlp<F> {
    fn name(&self) -> &'static str {
        "gvla-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, d) = l1.shape().dims2()?;
        let (hid, d1) = l2.shape().dims2()?;
        let (d2, hid2) = l3.shape().dims2()?;
        if d1 != d || d2 != d || hid2 != hid {
            candle_core::bail!("gvla-mlp: x [{n}, {d}], w1 [{hid}, {d1}], w2 [{d2}, {hid2}]");
        }
        let h = into_f32(s1.matmul(s2, (1, n, hid, d), l1, &l2.transpose(0, 1)?)?)?;
        let a = CpuStorage::F32(pass::<F>(Pass::Value, &h, &h));
        let a_layout = Layout::contiguous((n, hid));
        let out = a.matmul(s3, (1, n, d, hid), &a_layout, &l3.transpose(0, 1)?)?;
        let (h, a) = (
            Tensor::from_vec(h, (n, hid), &Device::Cpu)?,
            Tensor::from_vec(into_f32(a)?, (n, hid), &Device::Cpu)?,
        );
        self.saved.put((h, a));
        Ok((out, Shape::from((n, d))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w1: &Tensor,
        w2: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (h, a) = self.saved.get("gvla-mlp")?;
        // candle's matmul backward for `a.matmul(&w2.t())`: grad · (w2ᵀ)ᵀ and aᵀ · grad.
        let d_a = grad.matmul(&w2.t()?.t()?)?;
        let d_w2 = a.t()?.matmul(grad)?.t()?;
        let d_h = grad_accumulated::<F>(&h, &d_a)?;
        let d_x = d_h.matmul(&w1.t()?.t()?)?;
        let d_w1 = x.t()?.matmul(&d_h)?.t()?;
        Ok((Some(d_x), Some(d_w1), Some(d_w2)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::tests::bits;
    use crate::model::ops::{fast_gelu, gelu, linear};
    use candle_core::Var;

    /// Value and the gradients of x, W₁ and W₂ equal the composed ops' in every bit, for
    /// both GELUs (the graph's `0 + g` included), at a width off the vector lanes.
    #[test]
    fn fused_mlp_gives_the_bits_of_the_composed_ops() {
        let dev = Device::Cpu;
        let (n, d, hid) = (37, 12, 44);
        let var = |shape: (usize, usize), s: f64| {
            Var::from_tensor(&Tensor::randn(0f32, s as f32, shape, &dev).unwrap()).unwrap()
        };
        let (x, w1, w2) = (var((n, d), 1.5), var((hid, d), 0.4), var((d, hid), 0.3));
        let r = Tensor::randn(0f32, 1.0, (n, d), &dev).unwrap();
        type Pair = (
            fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
            fn(&Tensor) -> Result<Tensor>,
        );
        let pairs: [Pair; 2] = [
            (fused_mlp::<crate::model::ops::ExactGelu>, gelu),
            (
                fused_mlp::<crate::model::ops::fast_gelu::FastGelu>,
                fast_gelu,
            ),
        ];
        for (fused, act) in pairs {
            let (x_, w1_, w2_) = (x.as_tensor(), w1.as_tensor(), w2.as_tensor());
            let yf = fused(x_, w1_, w2_).unwrap();
            let yc = linear(&act(&linear(x_, w1_).unwrap()).unwrap(), w2_).unwrap();
            assert_eq!(bits(&yf), bits(&yc));
            let gf = (&yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (&yc * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &w1, &w2] {
                let (a, b) = (gf.get(v).unwrap(), gc.get(v).unwrap());
                assert_eq!(a.dims(), v.dims());
                assert_eq!(bits(a), bits(b));
            }
        }
        let narrow = Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap();
        assert!(
            fused_mlp::<crate::model::ops::ExactGelu>(&narrow, w1.as_tensor(), w2.as_tensor())
                .is_err()
        );
    }
}
