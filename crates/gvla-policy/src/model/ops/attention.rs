//! Fused causal self-attention, forward and backward, as one candle custom op on the
//! network's packed projection `qkv [B, T, 3·d]` (per token `[q | k | v]`, each
//! `[heads][d/heads]`), giving `y [B, T, d]` (per token `[heads][d/heads]`).
//!
//! Why: composed from candle ops, one attention layer is three strided copies out of the
//! packed projection, two batched matmuls, a scale, a mask add, a softmax and a transpose
//! copy, each allocating (and zero-filling) a `[B, heads, T, T]` or `[B, T, d]` buffer, and
//! its backward adds a zero-padded buffer per `narrow` before summing them. Here the
//! scores of one query row live in a `T`-long scratch, never as a `T × T` tensor: the
//! backward recomputes them from q and k (as FlashAttention does), and uses the identity
//! Σ_j p_ij·dp_ij = dy_i · y_i, so it needs nothing saved but the op's input and output.
//!
//! Every inner loop is an axpy or a reduction in a fixed set of 8 lanes, over keys padded
//! to whole lanes, compiled for the CPU's widest vector unit through `pulp`'s runtime
//! dispatch; the order of operations is fixed by the code, so the values do not depend on
//! which unit ran them. Work is split over the batch, one batch element per
//! task, so a gradient shard's one-thread pool runs it in order. The softmax uses the
//! libm-free `exp` of the GELU (≈ 2e-7 relative), so values differ from the composed ops
//! by float rounding only (tests below: forward, and gradients of q, k and v).

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};
use pulp::{Simd, WithSimd};

use super::{contiguous_f32, exp_poly, map_rows};

/// Causal self-attention over `qkv [B, T, 3·d]` with `heads` heads, differentiable.
pub fn causal_attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(CausalAttention { heads })
}

struct CausalAttention {
    heads: usize,
}

/// Lanes every key loop runs in: keys are padded to a multiple, so no loop has a remainder.
const LANES: usize = 8;

/// `n` rounded up to whole [`LANES`].
#[inline(always)]
fn padded(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}

/// The shape of one call: batch, sequence, its [`padded`] length (the stride of the
/// transposed keys), width, heads, head width, score scale.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    t: usize,
    tp: usize,
    d: usize,
    heads: usize,
    dh: usize,
    scale: f32,
}

impl Dims {
    /// Floats per batch element of the packed input `[T, 3d]` and of the output `[T, d]`.
    fn per_batch(&self) -> (usize, usize) {
        (self.t * 3 * self.d, self.t * self.d)
    }

    fn of(l: &Layout, heads: usize, op: &str) -> Result<Self> {
        let (b, t, three_d) = l.shape().dims3()?;
        let d = three_d / 3;
        if heads == 0 || three_d != 3 * d || d == 0 || !d.is_multiple_of(heads) {
            candle_core::bail!(
                "{op}: last dimension {three_d} is not 3 × a multiple of {heads} heads"
            );
        }
        let dh = d / heads;
        let scale = 1.0 / (dh as f32).sqrt();
        Ok(Self {
            b,
            t,
            tp: padded(t),
            d,
            heads,
            dh,
            scale,
        })
    }
}

/// One head of one batch element, copied out of the packed projection: q as `[T][dh]`
/// rows, k and v transposed as `[dh][T_p]` (zero past `T`), so every loop below runs along
/// keys in whole lanes.
struct Head {
    q: Vec<f32>,
    kt: Vec<f32>,
    vt: Vec<f32>,
}

impl Head {
    fn new(dm: &Dims) -> Self {
        Self {
            q: vec![0.0; dm.t * dm.dh],
            kt: vec![0.0; dm.tp * dm.dh],
            vt: vec![0.0; dm.tp * dm.dh],
        }
    }

    #[inline(always)]
    fn load(&mut self, x: &[f32], dm: &Dims, h: usize) {
        let (tp, d, dh) = (dm.tp, dm.d, dm.dh);
        for i in 0..dm.t {
            let tok = &x[i * 3 * d..(i + 1) * 3 * d];
            let at = |part: usize| &tok[part * d + h * dh..part * d + (h + 1) * dh];
            self.q[i * dh..(i + 1) * dh].copy_from_slice(at(0));
            for (c, (&k, &v)) in at(1).iter().zip(at(2)).enumerate() {
                self.kt[c * tp + i] = k;
                self.vt[c * tp + i] = v;
            }
        }
    }

    /// Row `c` of kᵀ (or vᵀ) up to key `n` (a multiple of [`LANES`]).
    #[inline(always)]
    fn key_row(m: &[f32], tp: usize, c: usize, n: usize) -> &[f32] {
        &m[c * tp..c * tp + n]
    }
}

/// `p[..padded(i + 1)]` ← softmax over keys `j ≤ i` of `scale · q_i · k_j`, exactly 0 for
/// the later keys of the last lane (so they add nothing wherever `p` multiplies). Returns
/// the padded length.
#[inline(always)]
fn probs(hd: &Head, dm: &Dims, i: usize, p: &mut [f32]) -> usize {
    let (dh, n, np) = (dm.dh, i + 1, padded(i + 1));
    let p = &mut p[..np];
    p.fill(0.0);
    for (c, &qc) in hd.q[i * dh..(i + 1) * dh].iter().enumerate() {
        axpy(p, qc, Head::key_row(&hd.kt, dm.tp, c, np));
    }
    let m = lanes(&p[..n], f32::NEG_INFINITY, f32::max);
    // Exponentials in a loop of their own (no running sum in it), so it vectorises.
    for s in p.iter_mut() {
        *s = exp_poly((*s - m) * dm.scale);
    }
    p[n..].fill(0.0);
    let inv = 1.0 / lanes(p, 0.0, |a, b| a + b);
    p.iter_mut().for_each(|s| *s *= inv);
    np
}

/// A reduction over 8 interleaved lanes, then across them: the lanes are plain arrays, so
/// the loop vectorises (a single running value would be one serial chain), and the order of
/// operations, so the result, is the same on every vector unit.
#[inline(always)]
fn lanes(x: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = f(*a, v);
        }
    }
    let mut r = acc.into_iter().fold(init, &f);
    for &v in rest {
        r = f(r, v);
    }
    r
}

/// `a · b` over 8 interleaved lanes (see [`lanes`]).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    let mut r = acc.into_iter().sum::<f32>();
    for (&u, &v) in ra.iter().zip(rb) {
        r += u * v;
    }
    r
}

/// `y += a · x`, element by element.
#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (o, &v) in y.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// Forward for one batch element: `x [T, 3d]` → `y [T, d]`.
#[inline(always)]
fn forward_one(x: &[f32], y: &mut [f32], dm: &Dims) {
    let (d, dh) = (dm.d, dm.dh);
    let mut hd = Head::new(dm);
    let mut p = vec![0.0f32; dm.tp];
    for h in 0..dm.heads {
        hd.load(x, dm, h);
        for i in 0..dm.t {
            let np = probs(&hd, dm, i, &mut p);
            let yi = &mut y[i * d + h * dh..i * d + (h + 1) * dh];
            for (c, o) in yi.iter_mut().enumerate() {
                *o = dot(&p[..np], Head::key_row(&hd.vt, dm.tp, c, np));
            }
        }
    }
}

/// Backward for one batch element: `dx [T, 3d]` from the input `x`, the output `y` and its
/// gradient `g` (both `[T, d]`). dq row by row; dk and dv accumulate transposed, along keys.
#[inline(always)]
fn backward_one(x: &[f32], y: &[f32], g: &[f32], dx: &mut [f32], dm: &Dims) {
    let (t, tp, d, dh) = (dm.t, dm.tp, dm.d, dm.dh);
    let mut hd = Head::new(dm);
    let (mut p, mut ds) = (vec![0.0f32; tp], vec![0.0f32; tp]);
    let (mut dq, mut dkt, mut dvt) = (
        vec![0.0f32; t * dh],
        vec![0.0f32; tp * dh],
        vec![0.0f32; tp * dh],
    );
    for h in 0..dm.heads {
        hd.load(x, dm, h);
        dkt.fill(0.0);
        dvt.fill(0.0);
        for i in 0..t {
            let n = probs(&hd, dm, i, &mut p);
            let row = i * d + h * dh..i * d + (h + 1) * dh;
            let (gi, yi) = (&g[row.clone()], &y[row]);
            // Σ_j p_ij · dp_ij = g_i · y_i (y_i = Σ_j p_ij v_j).
            let gy = dot(gi, yi);
            let ds = &mut ds[..n];
            ds.fill(0.0);
            for (c, &gc) in gi.iter().enumerate() {
                axpy(ds, gc, Head::key_row(&hd.vt, tp, c, n));
            }
            for (s, &pj) in ds.iter_mut().zip(&p[..n]) {
                *s = pj * (*s - gy) * dm.scale;
            }
            let qi = &hd.q[i * dh..(i + 1) * dh];
            for c in 0..dh {
                dq[i * dh + c] = dot(ds, Head::key_row(&hd.kt, tp, c, n));
                axpy(&mut dvt[c * tp..c * tp + n], gi[c], &p[..n]);
                axpy(&mut dkt[c * tp..c * tp + n], qi[c], ds);
            }
        }
        for i in 0..t {
            let tok = &mut dx[i * 3 * d..(i + 1) * 3 * d];
            tok[h * dh..(h + 1) * dh].copy_from_slice(&dq[i * dh..(i + 1) * dh]);
            for c in 0..dh {
                tok[d + h * dh + c] = dkt[c * tp + i];
                tok[2 * d + h * dh + c] = dvt[c * tp + i];
            }
        }
    }
}

/// [`forward_one`] as a `pulp` kernel: `with_simd` is inlined into a function compiled for
/// the detected vector unit, and with it every `#[inline(always)]` loop below (a closure
/// passed to `dispatch` is not inlined, and its loops stay at the baseline's SSE2).
struct Forward<'a> {
    x: &'a [f32],
    y: &'a mut [f32],
    dm: Dims,
}

impl WithSimd for Forward<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        forward_one(self.x, self.y, &self.dm);
    }
}

/// [`backward_one`] as a `pulp` kernel (see [`Forward`]).
struct Backward<'a> {
    x: &'a [f32],
    y: &'a [f32],
    g: &'a [f32],
    dx: &'a mut [f32],
    dm: Dims,
}

impl WithSimd for Backward<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        backward_one(self.x, self.y, self.g, self.dx, &self.dm);
    }
}

impl CustomOp1 for CausalAttention {
    fn name(&self) -> &'static str {
        "gvla-causal-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let dm = Dims::of(l, self.heads, self.name())?;
        let (tx, ty) = dm.per_batch();
        let mut y = vec![0f32; dm.b * ty];
        let arch = pulp::Arch::new();
        map_rows(&mut y, ty.max(1), |bi, yb| {
            arch.dispatch(Forward {
                x: &x[bi * tx..(bi + 1) * tx],
                y: yb,
                dm,
            });
        });
        Ok((CpuStorage::F32(y), Shape::from((dm.b, dm.t, dm.d))))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(arg.apply_op3_no_bwd(
            res,
            &g,
            &CausalAttentionBwd { heads: self.heads },
        )?))
    }
}

/// The gradient of [`CausalAttention`] with respect to its packed input.
struct CausalAttentionBwd {
    heads: usize,
}

impl CustomOp3 for CausalAttentionBwd {
    fn name(&self) -> &'static str {
        "gvla-causal-attention-bwd"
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
        let x = contiguous_f32(s1, l1, self.name())?;
        let y = contiguous_f32(s2, l2, self.name())?;
        let g = contiguous_f32(s3, l3, self.name())?;
        let dm = Dims::of(l1, self.heads, self.name())?;
        let (tx, ty) = dm.per_batch();
        if y.len() != dm.b * ty || g.len() != dm.b * ty {
            candle_core::bail!("{}: output or gradient is not [B, T, d]", self.name());
        }
        let mut dx = vec![0f32; dm.b * tx];
        let arch = pulp::Arch::new();
        map_rows(&mut dx, tx.max(1), |bi, dxb| {
            let (xs, ys) = (bi * tx..(bi + 1) * tx, bi * ty..(bi + 1) * ty);
            arch.dispatch(Backward {
                x: &x[xs],
                y: &y[ys.clone()],
                g: &g[ys],
                dx: dxb,
                dm,
            });
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::net::{attend, causal_mask, split_heads};
    use crate::model::ops::tests::max_abs_diff;
    use candle_core::{Device, Var};

    /// The composed ops the network runs without this op (`MicroVlaNet::composed_attention`).
    fn composed(qkv: &Tensor, heads: usize) -> Result<Tensor> {
        let (q, k, v) = split_heads(qkv, heads)?;
        attend(
            &q,
            &k,
            &v,
            Some(&causal_mask(qkv.dim(1)?, 0, qkv.device())?),
        )
    }

    /// The largest difference relative to the largest magnitude of `b`.
    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let scale = b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        max_abs_diff(a, b) / scale.max(1e-12)
    }

    /// Forward and the gradient of every part of the packed input against the composed ops,
    /// at a few shapes (one token, one head, uneven widths) and a non-uniform upstream.
    #[test]
    fn fused_attention_matches_the_composed_ops() {
        let dev = Device::Cpu;
        for (b, t, d, heads) in [(2, 7, 12, 3), (3, 1, 8, 2), (1, 33, 16, 1), (4, 48, 24, 4)] {
            let qkv =
                Var::from_tensor(&Tensor::randn(0f32, 1.5, (b, t, 3 * d), &dev).unwrap()).unwrap();
            let w = Tensor::randn(0f32, 1.0, (b, t, d), &dev).unwrap();
            let (yf, yc) = (
                causal_attention(qkv.as_tensor(), heads).unwrap(),
                composed(qkv.as_tensor(), heads).unwrap(),
            );
            assert_eq!(yf.dims(), yc.dims());
            assert!(
                max_rel(&yf, &yc) < 1e-5,
                "forward {:?}: {}",
                (b, t, d, heads),
                max_rel(&yf, &yc)
            );
            let gf = (&yf * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (&yc * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let (gf, gc) = (gf.get(&qkv).unwrap(), gc.get(&qkv).unwrap());
            for part in 0..3 {
                let (a, c) = (
                    gf.narrow(2, part * d, d).unwrap(),
                    gc.narrow(2, part * d, d).unwrap(),
                );
                let r = max_rel(&a, &c);
                assert!(
                    r < 1e-4,
                    "gradient of part {part} at {:?}: {r}",
                    (b, t, d, heads)
                );
            }
            // The gradient is not trivially zero anywhere it should not be.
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

    /// The causal mask holds: changing a later token changes no earlier output.
    #[test]
    fn earlier_outputs_ignore_later_tokens() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 9, 3 * 8), &dev).unwrap();
        let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let last = v.len() - 3 * 8;
        v[last..].iter_mut().for_each(|e| *e += 3.0);
        let x2 = Tensor::from_vec(v, (1, 9, 3 * 8), &dev).unwrap();
        let (a, b) = (
            causal_attention(&x, 2).unwrap(),
            causal_attention(&x2, 2).unwrap(),
        );
        let early = |y: &Tensor| {
            y.narrow(1, 0, 8)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(early(&a), early(&b));
        assert_ne!(
            a.narrow(1, 8, 1).unwrap().to_vec3::<f32>().unwrap(),
            b.narrow(1, 8, 1).unwrap().to_vec3::<f32>().unwrap()
        );
    }

    #[test]
    fn a_width_that_does_not_split_into_heads_is_an_error() {
        let x = Tensor::zeros((1, 2, 3 * 10), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(causal_attention(&x, 3).is_err());
    }
}
