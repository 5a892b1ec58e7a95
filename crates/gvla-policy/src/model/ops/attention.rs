//! Fused causal self-attention, forward and backward, as one candle custom op on the rows
//! of the network's packed projection `qkv [B·T, 3·d]` (per token `[q | k | v]`, each
//! `[heads][d/heads]`), giving `y [B·T, d]` (per token `[heads][d/heads]`).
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
//! to whole lanes, written in the 8-lane vector of `ops::lanes` (AVX2 registers where the
//! CPU has them, plain arrays elsewhere); the order of operations is fixed by the code, so
//! the values do not depend on which one ran them. Work is split over the batch, one batch element per
//! task, so a gradient shard's one-thread pool runs it in order. The softmax uses the
//! libm-free `exp` of the GELU (≈ 2e-7 relative), so values differ from the composed ops
//! by float rounding only (tests below: forward, and gradients of q, k and v).

use candle_core::Result;

use super::map_rows;

mod kernel;
#[cfg(test)]
mod op;
use super::lanes::{self, Lanes, LanesFn};
use kernel::{backward_one, forward_one};
#[cfg(test)]
pub(crate) use op::causal_attention;
#[cfg(test)]
use op::{CausalAttention, CausalAttentionBwd};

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

    /// The shape of `rows` packed rows of width `three_d`, sequences of `t` tokens.
    fn of_rows(rows: usize, three_d: usize, heads: usize, t: usize, op: &str) -> Result<Self> {
        if t == 0 || !rows.is_multiple_of(t) {
            candle_core::bail!("{op}: {rows} rows are not whole sequences of {t}");
        }
        let b = rows / t;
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
}

/// [`forward_one`] as a [`lanes::LanesFn`].
struct Forward<'a> {
    x: &'a [f32],
    y: &'a mut [f32],
    dm: Dims,
    blocked: bool,
}

impl LanesFn for Forward<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        forward_one(l, self.x, self.y, &self.dm, self.blocked);
    }
}

/// [`backward_one`] as a [`lanes::LanesFn`].
struct Backward<'a> {
    x: &'a [f32],
    y: &'a [f32],
    g: &'a [f32],
    dx: &'a mut [f32],
    dm: Dims,
    blocked: bool,
}

impl LanesFn for Backward<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        backward_one(l, self.x, self.y, self.g, self.dx, &self.dm, self.blocked);
    }
}

/// The attention's output `y [B·T, d]` of the packed rows `x [B·T, 3d]`, one batch element
/// per task.
fn forward_rows(x: &[f32], dm: Dims, blocked: bool) -> Vec<f32> {
    let (tx, ty) = dm.per_batch();
    let mut y = vec![0f32; dm.b * ty];
    let arch = pulp::Arch::new();
    map_rows(&mut y, ty.max(1), |bi, yb| {
        lanes::dispatch(
            arch,
            Forward {
                x: &x[bi * tx..(bi + 1) * tx],
                y: yb,
                dm,
                blocked,
            },
        );
    });
    y
}

/// The gradient of the packed rows `x` from the output `y` and its gradient `g`.
fn backward_rows(
    x: &[f32],
    y: &[f32],
    g: &[f32],
    dm: Dims,
    blocked: bool,
    op: &str,
) -> Result<Vec<f32>> {
    let (tx, ty) = dm.per_batch();
    if x.len() != dm.b * tx || y.len() != dm.b * ty || g.len() != dm.b * ty {
        candle_core::bail!("{op}: input, output or gradient is not [B·T, 3d] / [B·T, d]");
    }
    let mut dx = vec![0f32; dm.b * tx];
    let arch = pulp::Arch::new();
    map_rows(&mut dx, tx.max(1), |bi, dxb| {
        let (xs, ys) = (bi * tx..(bi + 1) * tx, bi * ty..(bi + 1) * ty);
        lanes::dispatch(
            arch,
            Backward {
                x: &x[xs],
                y: &y[ys.clone()],
                g: &g[ys],
                dx: dxb,
                dm,
                blocked,
            },
        );
    });
    Ok(dx)
}

/// The shape of packed rows `qkv` of width `3d` as slices.
fn dims_of_slice(qkv: &[f32], d: usize, heads: usize, seq: usize, op: &str) -> Result<Dims> {
    if d == 0 || !qkv.len().is_multiple_of(3 * d) {
        candle_core::bail!("{op}: {} floats are not rows of 3 × {d}", qkv.len());
    }
    Dims::of_rows(qkv.len() / (3 * d), 3 * d, heads, seq, op)
}

/// Causal attention on packed rows `qkv [rows, 3d]` as slices (`ops::attention_residual`
/// runs it inside its own op): the output `[rows, d]`.
pub(super) fn attention_rows(qkv: &[f32], d: usize, seq: usize, heads: usize) -> Result<Vec<f32>> {
    let dm = dims_of_slice(qkv, d, heads, seq, "gvla-attention-rows")?;
    Ok(forward_rows(qkv, dm, true))
}

/// The gradient of [`attention_rows`]' input from its output `y` and the output's
/// gradient `g`.
pub(super) fn attention_rows_grad(
    qkv: &[f32],
    y: &[f32],
    g: &[f32],
    d: usize,
    seq: usize,
    heads: usize,
) -> Result<Vec<f32>> {
    let op = "gvla-attention-rows-bwd";
    let dm = dims_of_slice(qkv, d, heads, seq, op)?;
    backward_rows(qkv, y, g, dm, true, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::net::{attend, causal_mask, split_heads};
    use crate::model::ops::tests::{bits, max_abs_diff};
    use candle_core::{Device, Tensor, Var};

    /// The op on `qkv [B, T, 3d]` (reshaped to rows and back), as the composed ops take it.
    fn causal_attention_3d(qkv: &Tensor, heads: usize) -> Result<Tensor> {
        let (b, t, three_d) = qkv.dims3()?;
        causal_attention(&qkv.reshape((b * t, three_d))?, t, heads)?.reshape((b, t, three_d / 3))
    }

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
                causal_attention_3d(qkv.as_tensor(), heads).unwrap(),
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
    /// Query rows in blocks give the bits of one row at a time (`kernel`), forward and
    /// backward, at lengths with and without a ragged tail and a head width off the lanes.
    #[test]
    fn blocked_rows_give_the_bits_of_single_rows() {
        let dev = Device::Cpu;
        for (b, t, d, heads) in [(2, 13, 12, 3), (1, 48, 96, 4), (2, 4, 8, 1), (1, 3, 8, 2)] {
            let qkv =
                Var::from_tensor(&Tensor::randn(0f32, 1.5, (b * t, 3 * d), &dev).unwrap()).unwrap();
            let w = Tensor::randn(0f32, 1.0, (b * t, d), &dev).unwrap();
            let run = |blocked: bool| {
                let y = qkv
                    .as_tensor()
                    .apply_op1(CausalAttention {
                        heads,
                        seq: t,
                        blocked,
                    })
                    .unwrap();
                let g = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
                (y, g.get(&qkv).unwrap().clone())
            };
            let ((yb, gb), (y1, g1)) = (run(true), run(false));
            assert_eq!(bits(&yb), bits(&y1), "forward at {:?}", (b, t, d, heads));
            assert_eq!(bits(&gb), bits(&g1), "backward at {:?}", (b, t, d, heads));
        }
    }

    #[test]
    fn earlier_outputs_ignore_later_tokens() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 9, 3 * 8), &dev).unwrap();
        let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let last = v.len() - 3 * 8;
        v[last..].iter_mut().for_each(|e| *e += 3.0);
        let x2 = Tensor::from_vec(v, (1, 9, 3 * 8), &dev).unwrap();
        let (a, b) = (
            causal_attention_3d(&x, 2).unwrap(),
            causal_attention_3d(&x2, 2).unwrap(),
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
        assert!(causal_attention_3d(&x, 3).is_err());
        let rows = Tensor::zeros((7, 3 * 8), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(
            causal_attention(&rows, 2, 2).is_err(),
            "7 rows are not pairs"
        );
        assert!(causal_attention(&rows, 0, 2).is_err());
    }
}

#[cfg(test)]
mod golden {
    use super::*;
    use candle_core::{Device, Layout, Tensor};

    /// A fixed pseudo-random input (an LCG in [−1.5, 1.5)), the same on every machine.
    fn lcg(n: usize, seed: u64) -> Vec<f32> {
        let mut x = seed;
        (0..n)
            .map(|_| {
                x = x
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((x >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 3.0
            })
            .collect()
    }

    /// The workspace's FNV-1a (`gvla_core::fnv1a64`) of a tensor's bits, little-endian.
    fn bit_hash(t: &Tensor) -> u64 {
        let bits = crate::model::ops::tests::bits(t);
        let bytes: Vec<u8> = bits.iter().flat_map(|b| b.to_le_bytes()).collect();
        gvla_core::fnv1a64(&bytes, 0)
    }

    /// The output's and the input gradient's hashes at `(B, T, d, heads)`.
    fn hashes(b: usize, t: usize, d: usize, heads: usize) -> (u64, u64) {
        let dev = Device::Cpu;
        let qkv = Tensor::from_vec(lcg(b * t * 3 * d, 1), (b * t, 3 * d), &dev).unwrap();
        let g = Tensor::from_vec(lcg(b * t * d, 2), (b * t, d), &dev).unwrap();
        let y = causal_attention(&qkv, t, heads).unwrap();
        let bw = CausalAttentionBwd {
            heads,
            seq: t,
            blocked: true,
        };
        let dx = qkv.apply_op3_no_bwd(&y, &g, &bw).unwrap();
        (bit_hash(&y), bit_hash(&dx))
    }

    const SHAPES: [(usize, usize, usize, usize); 3] =
        [(2, 48, 96, 4), (3, 37, 40, 8), (1, 160, 128, 4)];

    /// Output and input-gradient bits equal those of the kernels before they were written
    /// in `ops::lanes` (43d2dc0's arrays left to the compiler; `print_hashes` run on that
    /// kernel file; rehashed with the workspace's FNV-1a from the same, unchanged outputs
    /// while the first hashes still held): the full preset's width, a ragged sequence with an odd head
    /// width, and the benchmark's long sequence. Trained weights, so every reported number,
    /// do not move with the rewrite.
    #[test]
    fn kernels_give_the_bits_of_the_array_kernels() {
        let want: [(u64, u64); 3] = GOLDEN;
        for (shape, want) in SHAPES.iter().zip(want) {
            let (b, t, d, heads) = *shape;
            assert_eq!(hashes(b, t, d, heads), want, "at {shape:?}");
        }
    }

    /// The kernels on plain arrays (what a CPU without AVX2 runs) give the same bits as
    /// the op (AVX2 registers on this CI's machines) and the golden hashes, at the ragged
    /// shape.
    #[test]
    fn portable_kernels_give_the_golden_bits() {
        let (b, t, d, heads) = SHAPES[1];
        let (x, g) = (lcg(b * t * 3 * d, 1), lcg(b * t * d, 2));
        let dm = Dims::of(&Layout::contiguous((b * t, 3 * d)), heads, t, "test").unwrap();
        let (tx, ty) = dm.per_batch();
        let (mut y, mut dx) = (vec![0f32; b * ty], vec![0f32; b * tx]);
        for bi in 0..b {
            let (xs, ys) = (bi * tx..(bi + 1) * tx, bi * ty..(bi + 1) * ty);
            forward_one(
                lanes::Portable,
                &x[xs.clone()],
                &mut y[ys.clone()],
                &dm,
                true,
            );
            let (yb, gb) = (&y[ys.clone()], &g[ys]);
            backward_one(
                lanes::Portable,
                &x[xs.clone()],
                yb,
                gb,
                &mut dx[xs],
                &dm,
                true,
            );
        }
        let dev = Device::Cpu;
        let y = Tensor::from_vec(y, b * ty, &dev).unwrap();
        let dx = Tensor::from_vec(dx, b * tx, &dev).unwrap();
        assert_eq!((bit_hash(&y), bit_hash(&dx)), GOLDEN[1]);
        assert_eq!(hashes(b, t, d, heads), GOLDEN[1]);
    }

    /// Prints the hashes (how `GOLDEN` was recorded).
    #[test]
    #[ignore]
    fn print_hashes() {
        for (b, t, d, heads) in SHAPES {
            let (y, dx) = hashes(b, t, d, heads);
            eprintln!("GOLDEN ({y:#018x}, {dx:#018x}),");
        }
    }

    const GOLDEN: [(u64, u64); 3] = [
        (0xc9b7_7fdd_6f97_8f34, 0x0fe9_544a_53f0_3364),
        (0xa9b6_db2e_0dcf_a9e3, 0x653f_3b8c_55d1_af87),
        (0xc90b_1919_b858_ddc4, 0x5ab3_cb86_463e_63ed),
    ];
}
