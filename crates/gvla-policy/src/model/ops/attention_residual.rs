//! The first half of a block, `h + Attn(norm(h) W_qkvᵀ) W_oᵀ` on rows `h [N, d]`, as one
//! differentiable candle op (the layer norm with its gain, the packed projection, the causal
//! attention, the output projection and the residual add).
//!
//! Why: composed, this half is the norm, the attention and two matmul nodes on transposed
//! weights, and an add, and candle's backward adds each node's gradient into a fresh
//! zero-filled buffer before using it — per block and step, three `[N, d]` buffers (the
//! norm's output, the attention's, the output product's) and one `[N, 3d]` (the packed
//! product's) zeroed, added into and thrown away (with the MLP half's, the `memset`,
//! `clear_page` and binary-map frames of a training step's profile, BENCHMARKS.md, session
//! 19). Here the op keeps the activations the graph kept (the norm's output, the packed
//! projection, the attention's output) and its backward makes the four gradients directly.
//! The two weights reach the op as one tensor `[W_qkv; W_o]` (`[4d, d]`, one `cat` node),
//! because a candle op takes at most three inputs; the `cat`'s backward hands each weight
//! its rows of the gradient.
//!
//! **The graph's bits**: every product is the storage's matmul in the layouts
//! `Tensor::matmul` gives it in the composed graph (forward `x · (Wᵀ)`, backward
//! `g · (Wᵀ)ᵀ` and `xᵀ · g`), the norm and the attention run their ops' own kernels, and
//! where the graph added a gradient into zeros before using it, `0 + g` is kept
//! ([`plus_zero`]: it turns a `-0.0` into `+0.0` and changes nothing else). The incoming
//! gradient is already such a sum (candle's store accumulates every node's gradient from
//! zeros). A test compares every bit of the value and the four gradients with the composed
//! ops.

use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};

use super::attention::{attention_rows, attention_rows_grad};
use super::norm::{gain_grad_all, norm_all, norm_grad_all};
use super::{contiguous_f32, into_f32, ForBackward};

/// `h + Attn(norm(h) W_qkvᵀ) W_oᵀ` for rows `h [N, d]` of sequences of `seq` tokens, the
/// norm's `gain [d]`, `w_qkv [3d, d]`, `w_o [d, d]`; differentiable in all four.
pub fn attention_residual(
    h: &Tensor,
    gain: &Tensor,
    w_qkv: &Tensor,
    w_o: &Tensor,
    seq: usize,
    heads: usize,
    eps: f32,
) -> Result<Tensor> {
    let w = Tensor::cat(&[w_qkv, w_o], 0)?;
    h.contiguous()?.apply_op3(
        &gain.contiguous()?,
        &w,
        AttentionResidual {
            seq,
            heads,
            eps,
            saved: ForBackward::new(),
        },
    )
}

/// The forward's activations the backward reads: the norm's output `[N, d]`, the packed
/// projection `[N, 3d]`, the attention's output `[N, d]`.
struct Saved {
    a: CpuStorage,
    qkv: CpuStorage,
    y: CpuStorage,
}

struct AttentionResidual {
    seq: usize,
    heads: usize,
    eps: f32,
    saved: ForBackward<Arc<Saved>>,
}

const NAME: &str = "gvla-attention-residual";

/// The `f32` data of a storage the op made.
fn f32s(s: &CpuStorage) -> Result<&[f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        _ => candle_core::bail!("{NAME}: f32 only"),
    }
}

/// candle's CPU matmul of `lhs` (layout `ll`, `[m, k]`) by `rhs` (`rl`, `[k, n]`): the call
/// `Tensor::matmul` makes for 2-D tensors in these layouts.
fn matmul(lhs: &CpuStorage, ll: &Layout, rhs: &CpuStorage, rl: &Layout) -> Result<CpuStorage> {
    let (m, k) = ll.shape().dims2()?;
    let (k2, n) = rl.shape().dims2()?;
    if k != k2 {
        candle_core::bail!("{NAME}: product of [{m}, {k}] and [{k2}, {n}]");
    }
    lhs.matmul(rhs, (1, m, n, k), ll, rl)
}

/// The graph's `0 + g` where it added a gradient into a zero-filled buffer.
fn plus_zero(s: CpuStorage) -> Result<CpuStorage> {
    let mut v = into_f32(s)?;
    // `x + 0.0` is `0.0 + x` bit for bit (addition commutes, signed zeros too); the
    // compiler keeps it, since it is no identity at `-0.0`.
    v.iter_mut().for_each(|x| *x += 0.0);
    Ok(CpuStorage::F32(v))
}

/// The CPU storage of a tensor the op reads.
fn cpu(s: &Storage) -> Result<&CpuStorage> {
    match s {
        Storage::Cpu(c) => Ok(c),
        _ => candle_core::bail!("{NAME}: CPU tensors only"),
    }
}

/// `[N, d]` of the rows, checked against the gain `[d]` and the packed weight `[4d, d]`.
fn dims(h: &Layout, gain: &Layout, w: &Layout) -> Result<(usize, usize)> {
    let (n, d) = h.shape().dims2()?;
    let (four_d, d2) = w.shape().dims2()?;
    if gain.shape().elem_count() != d || d2 != d || four_d != 4 * d {
        candle_core::bail!(
            "{NAME}: rows [{n}, {d}], gain {:?}, packed weight [{four_d}, {d2}]",
            gain.shape().dims()
        );
    }
    Ok((n, d))
}

/// `[rows, cols]` of a transposed `[cols, rows]` product, as the `[W_qkv; W_o]` rows.
fn transposed_into(out: &mut [f32], g: &[f32], rows: usize, cols: usize) {
    for (r, row) in out.chunks_mut(cols).take(rows).enumerate() {
        for (c, o) in row.iter_mut().enumerate() {
            *o = g[c * rows + r];
        }
    }
}

impl CustomOp3 for AttentionResidual {
    fn name(&self) -> &'static str {
        NAME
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
        let (n, d) = dims(l1, l2, l3)?;
        let x = contiguous_f32(s1, l1, NAME)?;
        let gain = contiguous_f32(s2, l2, NAME)?;
        let rows = Layout::contiguous((n, d));
        let a = CpuStorage::F32(norm_all(x, d, self.eps, Some(gain)));
        // `a.matmul(&w_qkv.t())` and `y.matmul(&w_o.t())`, on the packed weight's rows.
        let w_qkv_t = l3.narrow(0, 0, 3 * d)?.transpose(0, 1)?;
        let w_o_t = l3.narrow(0, 3 * d, d)?.transpose(0, 1)?;
        let qkv = matmul(&a, &rows, s3, &w_qkv_t)?;
        let y = CpuStorage::F32(attention_rows(f32s(&qkv)?, d, self.seq, self.heads)?);
        // The residual, as the graph's `h + p`.
        let mut out = into_f32(matmul(&y, &rows, s3, &w_o_t)?)?;
        out.iter_mut().zip(x).for_each(|(p, &h)| *p += h);
        self.saved.put(Arc::new(Saved { a, qkv, y }));
        Ok((CpuStorage::F32(out), Shape::from((n, d))))
    }

    fn bwd(
        &self,
        h: &Tensor,
        gain: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let saved = self.saved.get(NAME)?;
        let grad = grad.contiguous()?;
        let (hs, hl) = h.storage_and_layout();
        let (gs, gl) = gain.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (ds, dl) = grad.storage_and_layout();
        let (hs, gs, ws, ds) = (cpu(&hs)?, cpu(&gs)?, cpu(&ws)?, cpu(&ds)?);
        let (n, d) = dims(hl, gl, wl)?;
        let grads = Grads {
            x: contiguous_f32(hs, hl, NAME)?,
            gain: contiguous_f32(gs, gl, NAME)?,
            w: (ws, wl),
            g: (ds, dl),
            n,
            d,
        }
        .run(self, &saved)?;
        let dev = h.device();
        Ok((
            Some(Tensor::from_vec(grads.0, (n, d), dev)?),
            Some(Tensor::from_vec(grads.1, gain.shape(), dev)?),
            Some(Tensor::from_vec(grads.2, (4 * d, d), dev)?),
        ))
    }
}

/// The backward's inputs: the rows, the gain, the packed weight and the incoming gradient.
struct Grads<'a> {
    x: &'a [f32],
    gain: &'a [f32],
    w: (&'a CpuStorage, &'a Layout),
    g: (&'a CpuStorage, &'a Layout),
    n: usize,
    d: usize,
}

impl Grads<'_> {
    /// The gradients of the rows, the gain and the packed weight, in the graph's order of
    /// products (module doc).
    fn run(self, op: &AttentionResidual, s: &Saved) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let (n, d) = (self.n, self.d);
        let (rows, rows3) = (Layout::contiguous((n, d)), Layout::contiguous((n, 3 * d)));
        let (ws, wl) = self.w;
        let (gs, gl) = self.g;
        // p = y · W_oᵀ: the graph's `g · (W_oᵀ)ᵀ` (W_o's own layout) and `yᵀ · g`.
        let dy = plus_zero(matmul(gs, gl, ws, &wl.narrow(0, 3 * d, d)?)?)?;
        let dwo_t = matmul(&s.y, &rows.transpose(0, 1)?, gs, gl)?;
        let dqkv =
            attention_rows_grad(f32s(&s.qkv)?, f32s(&s.y)?, f32s(&dy)?, d, op.seq, op.heads)?;
        let dqkv = plus_zero(CpuStorage::F32(dqkv))?;
        // qkv = a · W_qkvᵀ, the same two products.
        let da = plus_zero(matmul(&dqkv, &rows3, ws, &wl.narrow(0, 0, 3 * d)?)?)?;
        let dwqkv_t = matmul(&s.a, &rows.transpose(0, 1)?, &dqkv, &rows3)?;
        // The norm's backward as `LayerNormGain`'s: the gain's gradient from the incoming
        // one, the input's through `g ⊙ gain`.
        let mut dn = into_f32(da)?;
        let d_gain = gain_grad_all(self.x, &dn, d, op.eps);
        for row in dn.chunks_mut(d) {
            row.iter_mut().zip(self.gain).for_each(|(v, &k)| *v *= k);
        }
        let dx = norm_grad_all(self.x, &dn, d, op.eps);
        // h feeds the residual (`0 + g`) and the norm.
        let g = contiguous_f32(gs, gl, NAME)?;
        let dh = g.iter().zip(&dx).map(|(&g, &n)| (0.0 + g) + n).collect();
        let mut dw = vec![0f32; 4 * d * d];
        let (dw_qkv, dw_o) = dw.split_at_mut(3 * d * d);
        transposed_into(dw_qkv, f32s(&dwqkv_t)?, 3 * d, d);
        transposed_into(dw_o, f32s(&dwo_t)?, d, d);
        Ok((dh, d_gain, dw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::tests::bits;
    use crate::model::ops::{causal_attention, layer_norm_gain, linear};
    use candle_core::{Device, Var};

    /// The composed half the op replaces (`MicroVlaNet::blocks_on_rows` before it).
    fn composed(
        h: &Tensor,
        gain: &Tensor,
        wqkv: &Tensor,
        wo: &Tensor,
        seq: usize,
        heads: usize,
    ) -> Result<Tensor> {
        let a = layer_norm_gain(h, gain, 1e-5)?;
        let y = causal_attention(&linear(&a, wqkv)?, seq, heads)?;
        h + linear(&y, wo)?
    }

    /// Value and the gradients of h, the gain, W_qkv and W_o equal the composed ops' in
    /// every bit, at a head width of whole vectors and one off them.
    #[test]
    fn fused_half_gives_the_bits_of_the_composed_ops() {
        let dev = Device::Cpu;
        for (b, seq, d, heads) in [(3, 7, 12, 3), (2, 19, 16, 2), (1, 1, 24, 3)] {
            let n = b * seq;
            let var = |shape: &[usize], s: f32| {
                Var::from_tensor(&Tensor::randn(0f32, s, shape, &dev).unwrap()).unwrap()
            };
            let h = var(&[n, d], 1.5);
            let gain = Var::from_tensor(&(var(&[d], 0.2).as_tensor() + 1.0).unwrap()).unwrap();
            let (wqkv, wo) = (var(&[3 * d, d], 0.4), var(&[d, d], 0.3));
            let r = Tensor::randn(0f32, 1.0, (n, d), &dev).unwrap();
            let args = (
                h.as_tensor(),
                gain.as_tensor(),
                wqkv.as_tensor(),
                wo.as_tensor(),
            );
            let yf = attention_residual(args.0, args.1, args.2, args.3, seq, heads, 1e-5).unwrap();
            let yc = composed(args.0, args.1, args.2, args.3, seq, heads).unwrap();
            assert_eq!(bits(&yf), bits(&yc));
            let gf = (&yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (&yc * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&h, &gain, &wqkv, &wo] {
                let (a, c) = (gf.get(v).unwrap(), gc.get(v).unwrap());
                assert_eq!(a.dims(), v.dims());
                assert_eq!(bits(a), bits(c), "shape {:?}", v.dims());
            }
        }
    }

    /// Mismatched shapes are errors, not panics.
    #[test]
    fn shapes_that_do_not_fit_are_errors() {
        let dev = Device::Cpu;
        let t = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &dev).unwrap();
        let (h, gain, wqkv, wo) = (t(&[6, 8]), t(&[8]), t(&[24, 8]), t(&[8, 8]));
        assert!(attention_residual(&h, &t(&[4]), &wqkv, &wo, 3, 2, 1e-5).is_err());
        assert!(attention_residual(&h, &gain, &t(&[16, 8]), &wo, 3, 2, 1e-5).is_err());
        assert!(attention_residual(&h, &gain, &wqkv, &wo, 4, 2, 1e-5).is_err());
        assert!(attention_residual(&h, &gain, &wqkv, &wo, 3, 3, 1e-5).is_err());
        assert!(attention_residual(&h, &gain, &wqkv, &wo, 3, 2, 1e-5).is_ok());
    }
}
