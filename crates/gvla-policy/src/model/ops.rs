//! Fused softmax (last dim) and layer norm (no affine) with backward passes, as candle
//! custom ops. candle 0.11's own fast versions have no backward (gradients silently come
//! back `None`), and the versions composed from primitives cost 4–5× the forward in
//! backward; these compute forward and backward in one pass over each row.
//!
//! And the first half of a transformer block as one op ([`attention_residual`]: the norm,
//! the packed QKV projection, causal self-attention without a `T × T` tensor, the output
//! projection and the residual, forward and backward; `ModelConfig::fused_attention`),
//! and the second half's MLP ([`mlp`]).
//!
//! And GELU (tanh approximation): candle's own `gelu()` has a backward, but composes it
//! from 13 tensor passes (`powf`, `tanh`, affine and binary maps), each allocating a
//! buffer; the profile of a training step put those passes and their page clearing among
//! the largest costs after the matmuls (BENCHMARKS.md). [`gelu`] runs the same f32
//! operations in the same order in one pass, so its output and gradient are bit-identical
//! to candle's (a test checks every bit): trained weights, and so every reported number,
//! do not move. [`fast_gelu`] is the same function without libm (vectorised, a few ulps
//! off), for models whose `ModelConfig::fast_gelu` is set.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

mod attention;
mod attention_residual;
mod exp;
mod exp64;
mod expf;
mod fast_gelu;
pub(crate) mod lanes;
mod matvec;
mod mlp;
mod norm;
mod unary;
#[cfg(test)]
pub(crate) use attention::causal_attention;
pub use attention_residual::attention_residual;
use exp::exp_poly;
pub(crate) use exp::ROUND_SHIFT;
pub(crate) use exp64::exp_in_place;
pub(crate) use expf::exp_shifted;
#[cfg(target_arch = "x86_64")]
pub(crate) use expf::exp_shifted_v4;
#[cfg(test)]
pub(crate) use expf::expf;
pub use fast_gelu::fast_gelu;
pub(crate) use fast_gelu::fast_gelu_value;
pub(crate) use matvec::rows_times;
pub(crate) use norm::norm_rows;
pub use norm::{layer_norm, layer_norm_gain};
use unary::{unary, UnaryFn};

/// Rows shorter than this are processed on one thread (spawning costs more than it saves).
const PAR_MIN_ELEMS: usize = 1 << 14;

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &'static str) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

/// What a fused op's forward keeps for its backward (candle calls `cpu_fwd` and `bwd` on
/// the same op value, through `&self`).
struct ForBackward<T>(std::sync::Mutex<Option<T>>);

impl<T: Clone> ForBackward<T> {
    fn new() -> Self {
        Self(std::sync::Mutex::new(None))
    }

    fn put(&self, v: T) {
        *self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(v);
    }

    /// The kept value; an error where the backward runs before any forward.
    fn get(&self, op: &str) -> Result<T> {
        let v = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone();
        v.ok_or_else(|| candle_core::Error::Msg(format!("{op}: backward before forward")))
    }
}

/// The `f32` data of a storage an op made (candle's matmul, a kernel's output).
fn into_f32(s: CpuStorage) -> Result<Vec<f32>> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        _ => candle_core::bail!("fused op: f32 only"),
    }
}

fn last_dim(l: &Layout) -> Result<usize> {
    match l.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => candle_core::bail!("fused op: empty last dimension"),
    }
}

fn map_rows(out: &mut [f32], d: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if out.len() >= PAR_MIN_ELEMS {
        out.par_chunks_mut(d).enumerate().for_each(|(i, r)| f(i, r));
    } else {
        out.chunks_mut(d).enumerate().for_each(|(i, r)| f(i, r));
    }
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "gvla-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let d = last_dim(l)?;
        let mut out = vec![0f32; x.len()];
        map_rows(&mut out, d, |i, row| {
            let xr = &x[i * d..(i + 1) * d];
            let m = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            // glibc's expf, bit for bit (`ops::expf`; the row decoder's attention shares it).
            exp_shifted(xr, m, row);
            let mut sum = 0f32;
            for o in row.iter() {
                sum += *o;
            }
            let inv = 1.0 / sum;
            row.iter_mut().for_each(|o| *o *= inv);
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(res.apply_op2_no_bwd(&g, &SoftmaxBwd)?))
    }
}

/// dx = y ⊙ (g − ⟨g, y⟩) per row.
struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "gvla-softmax-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = contiguous_f32(s1, l1, self.name())?;
        let g = contiguous_f32(s2, l2, self.name())?;
        let d = last_dim(l1)?;
        let mut out = vec![0f32; y.len()];
        map_rows(&mut out, d, |i, row| {
            let (yr, gr) = (&y[i * d..(i + 1) * d], &g[i * d..(i + 1) * d]);
            let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
            for ((o, &yv), &gv) in row.iter_mut().zip(yr).zip(gr) {
                *o = yv * (gv - dot);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// candle 0.11's f32 constant in its GELU forward.
#[allow(clippy::excessive_precision)]
const SQRT_TWO_OVER_PI_F32: f32 = 0.79788456080286535587989211986876373;

/// GELU, tanh approximation, as candle 0.11 computes `UnaryOp::Gelu` for f32. The
/// gradient element by element exactly as candle's backprop does: `t = tanh(0.0356774·x³ +
/// 0.797885·x)`, `grad · (0.5·t + (0.0535161·x³ + 0.398942·x)·(1 − t²) + 0.5)`, each tensor
/// op's rounding kept (an affine `a·v + b` is one f32 multiply then one add; `powf` as
/// candle calls it).
struct ExactGelu;

impl UnaryFn for ExactGelu {
    const NAME: &'static str = "gvla-gelu";
    const BWD_NAME: &'static str = "gvla-gelu-bwd";

    fn value(v: f32) -> f32 {
        0.5 * v * (1.0 + f32::tanh(SQRT_TWO_OVER_PI_F32 * v * (1.0 + 0.044715 * v * v)))
    }

    fn grad(x: f32, g: f32) -> f32 {
        // Affine ops take their f64 constants as f32 and add their (here zero) offset.
        let affine = |v: f32, mul: f64, add: f64| v * (mul as f32) + (add as f32);
        // black_box: with a literal exponent the compiler may rewrite `powf(v, 2.0)` as
        // `v * v`, which is not libm's powf in every last bit (candle's exponent is a
        // runtime value).
        let (three, two) = (std::hint::black_box(3.0f32), std::hint::black_box(2.0f32));
        let cube = x.powf(three);
        let t = (affine(cube, 0.0356774, 0.0) + affine(x, 0.797885, 0.0)).tanh();
        let left = affine(t, 0.5, 0.0);
        let slope = affine(cube, 0.0535161, 0.0) + affine(x, 0.398942, 0.0);
        let one_minus = affine(t.powf(two), -1.0, 1.0);
        g * affine(left + slope * one_minus, 1.0, 0.5)
    }
}

/// Whether two slices hold the same floats bit for bit (and are as long): the one test of
/// "the same bits" that the row paths' checks and the decoder's twin rows use.
pub(crate) fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// [`gelu`] at one element (the row decoder's step).
pub(crate) fn gelu_value(x: f32) -> f32 {
    ExactGelu::value(x)
}

/// GELU (tanh approximation), differentiable; bit-identical to candle's `Tensor::gelu` in
/// value and gradient for f32 (module docs).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    unary::<ExactGelu>(x)
}

/// A block's MLP `GELU(x W₁ᵀ) W₂ᵀ` on rows `x [N, d]` (`w1 [h, d]`, `w2 [d, h]`) as one
/// differentiable op with the composed ops' bits (`ops/mlp.rs` says why); the libm-free
/// GELU where `fast` (`ModelConfig::fast_gelu`).
pub fn mlp(x: &Tensor, w1: &Tensor, w2: &Tensor, fast: bool) -> Result<Tensor> {
    if fast {
        mlp::fused_mlp::<fast_gelu::FastGelu>(x, w1, w2)
    } else {
        mlp::fused_mlp::<ExactGelu>(x, w1, w2)
    }
}

/// Softmax over the last dimension, differentiable.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

/// `x Wᵀ` on the rows of `x [.., in]` for a weight `w [out, in]`, as one 2-D matmul over
/// all rows.
///
/// Why not candle_nn's `Linear` or `broadcast_matmul`: both broadcast `W` over a 3-D
/// input's batch dimension, so the backward computes one weight gradient per sample (a `[B,
/// out, in]` buffer, each from a `T`-deep product) and then sums them in a strided
/// reduction — the largest cost after the matmuls in a training step's profile
/// (BENCHMARKS.md, session 14). Here the weight gradient is one `B·T`-deep product. A 2-D
/// input takes the same single matmul as `Linear` did.
pub fn linear(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dims = x.dims();
    let (out, inner) = w.dims2()?;
    let Some((&last, lead)) = dims.split_last() else {
        candle_core::bail!("linear: a scalar input");
    };
    if last != inner {
        candle_core::bail!("linear: input width {last}, weight [{out}, {inner}]");
    }
    if lead.len() == 1 {
        // A 2-D input needs no reshape: each reshape is a graph node whose backward costs a
        // zero-filled buffer and an add (`attention_residual` says why that matters).
        return x.matmul(&w.t()?);
    }
    let rows = lead.iter().product::<usize>();
    let y = x.reshape((rows, inner))?.matmul(&w.t()?)?;
    let mut shape = lead.to_vec();
    shape.push(out);
    y.reshape(shape)
}

/// A bias-free linear layer on [`linear`] (the micro VLA, the latent tier and the
/// verbalizer hold their projections as these).
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
}

impl Linear {
    pub fn new(weight: Tensor) -> Self {
        Self { weight }
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        linear(x, &self.weight)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn composed_ln(x: &Tensor, eps: f64) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + eps)?.sqrt()?)
    }

    /// Every element's bits (the bit-for-bit tests of the fused ops and the row decoder).
    pub(crate) fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.iter().map(|f| f.to_bits()).collect()
    }

    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// Forward and gradient of both fused ops against the composed versions.
    #[test]
    fn fused_ops_match_composed_forward_and_backward() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (3, 5, 17), &dev).unwrap())).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 5, 17), &dev).unwrap();
        type Pair = (fn(&Tensor) -> Result<Tensor>, fn(&Tensor) -> Result<Tensor>);
        let pairs: [Pair; 2] = [
            (softmax_last_dim, |t| candle_nn::ops::softmax(t, D::Minus1)),
            (|t| layer_norm(t, 1e-5), |t| composed_ln(t, 1e-5)),
        ];
        for (fused, composed) in pairs {
            let (yf, yc) = (
                fused(x.as_tensor()).unwrap(),
                composed(x.as_tensor()).unwrap(),
            );
            assert!(max_abs_diff(&yf, &yc) < 1e-5);
            let gf = (yf * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (yc * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let (gf, gc) = (gf.get(&x).unwrap(), gc.get(&x).unwrap());
            let d = max_abs_diff(gf, gc);
            assert!(d < 2e-6, "gradient mismatch {d}");
            // The gradient is not trivially zero.
            assert!(
                gf.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 1e-3
            );
        }
    }

    /// Value and gradient equal candle's `gelu()` in every bit, on inputs spanning the
    /// tails, zero and both signs (so the fused op cannot move a trained weight).
    #[test]
    fn fused_gelu_is_bit_identical_to_candles() {
        let dev = Device::Cpu;
        let mut v: Vec<f32> = Tensor::randn(0f32, 3.0, 40_000, &dev)
            .unwrap()
            .to_vec1()
            .unwrap();
        v.extend([0.0, -0.0, 1e-30, -1e-30, 8.0, -8.0, 20.0, -20.0]);
        let n = v.len();
        let x = Var::from_tensor(&Tensor::from_vec(v, n, &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let (yf, yc) = (gelu(x.as_tensor()).unwrap(), x.as_tensor().gelu().unwrap());
        assert_eq!(bits(&yf), bits(&yc));
        let gf = (yf * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gc = (yc * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(bits(gf.get(&x).unwrap()), bits(gc.get(&x).unwrap()));
    }

    /// [`linear`] against candle's broadcast matmul on a 3-D input: the same values, and
    /// the weight's gradient within summation rounding (one `B·T`-deep product instead of a
    /// sum of per-sample products).
    #[test]
    fn linear_matches_the_broadcast_matmul() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 9, 13), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (6, 13), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, (4, 9, 6), &dev).unwrap();
        let a = linear(x.as_tensor(), w.as_tensor()).unwrap();
        let b = x
            .as_tensor()
            .broadcast_matmul(&w.as_tensor().t().unwrap())
            .unwrap();
        assert_eq!(a.dims(), &[4, 9, 6]);
        assert!(max_abs_diff(&a, &b) < 1e-5);
        let ga = (a * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (b * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &w] {
            let (p, q) = (ga.get(v).unwrap(), gb.get(v).unwrap());
            assert_eq!(p.dims(), v.dims());
            assert!(
                max_abs_diff(p, q) < 1e-4,
                "gradient off by {}",
                max_abs_diff(p, q)
            );
        }
        let narrow = Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap();
        assert!(linear(&narrow, w.as_tensor()).is_err());
    }

    #[test]
    fn non_contiguous_input_is_handled() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (4, 6), &dev).unwrap().t().unwrap();
        let a = softmax_last_dim(&x).unwrap();
        let b = candle_nn::ops::softmax(&x, D::Minus1).unwrap();
        assert!(max_abs_diff(&a, &b) < 1e-6);
    }
}
