//! The governor network in plain f32 for scoring one decision on the hot path: the input
//! standardisation folded into the first layer, the hidden layers' weights also kept in
//! blocks of [`BLOCK`] outputs (`[in][16]` each), and the layers computed a block at a time
//! inside `pulp`'s runtime dispatch (AVX-512 or AVX2 where the CPU has them).
//!
//! Why: computed one output at a time (a dot product per hidden unit, each ending in a sum
//! across its eight lanes) and compiled for the baseline's SSE2, the three networks of the
//! demo's governor (hidden 256) took about 58 µs per decision, some 6 % of a batched fast
//! decision (`perf`, BENCHMARKS.md, session 28). With a block's weights side by side per
//! input, one vector holds sixteen outputs' partial sums, so no sum crosses lanes, every
//! multiply and add covers sixteen outputs, and a block's weights are read in order.
//!
//! **The bits of the per-output dot products**: output `j` of a layer is, as before,
//! eight partial sums `0 + w_j,i·x_i + w_j,i+8·x_i+8 + …` (lane `i` of the dot), those
//! added in lane order, then the inputs past the last whole eight one by one, then the
//! bias, then the ReLU — each lane of a block runs exactly those operations, so the score
//! is the same in every bit on every vector unit (a test compares them with the
//! per-output loops).

use candle_core::{Device, Tensor};

use super::MlpTensors;
use crate::GovernorError;

/// Outputs per block: one AVX-512 register of partial sums (two AVX2 ones).
const BLOCK: usize = 16;
/// Partial sums per output: the lanes of the per-output dot product.
const LANES: usize = 8;

/// `a · b` as eight interleaved partial sums (`s_i += a_i b_i`, no fused multiply-add),
/// those summed in lane order, then the tail: the last layer's one output, and the rule
/// every block of [`relu_layer`] reproduces.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut s = [0.0f32; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for i in 0..LANES {
            s[i] += x[i] * y[i];
        }
    }
    s.iter().sum::<f32>() + tail
}

/// The eight partial sums of one block's sixteen outputs for one input: field `i` holds
/// lane `i` of each output's [`dot`]. Named fields, not an array indexed in a loop: such an
/// array went through memory (161 µs a network against 12 µs for the per-output loops,
/// measured); after inlining, these stay in registers.
#[derive(Clone, Copy)]
struct Partials(
    [f32; BLOCK],
    [f32; BLOCK],
    [f32; BLOCK],
    [f32; BLOCK],
    [f32; BLOCK],
    [f32; BLOCK],
    [f32; BLOCK],
    [f32; BLOCK],
);

impl Partials {
    #[inline(always)]
    fn zero() -> Self {
        let z = [0f32; BLOCK];
        Self(z, z, z, z, z, z, z, z)
    }

    /// One whole eight of inputs `xc` on the block's weights for them, `wc [8][16]`.
    /// Plain calls on constant indices, no closures: a closure is compiled apart from the
    /// dispatched function, for the baseline's SSE2, and called (seen in the disassembly).
    #[inline(always)]
    fn add_eight(&mut self, wc: &[[f32; BLOCK]], xc: &[f32; LANES]) {
        mac(&mut self.0, &wc[0], xc[0]);
        mac(&mut self.1, &wc[1], xc[1]);
        mac(&mut self.2, &wc[2], xc[2]);
        mac(&mut self.3, &wc[3], xc[3]);
        mac(&mut self.4, &wc[4], xc[4]);
        mac(&mut self.5, &wc[5], xc[5]);
        mac(&mut self.6, &wc[6], xc[6]);
        mac(&mut self.7, &wc[7], xc[7]);
    }

    /// The block's outputs into `out [16]`: per lane `j` the partial sums added in lane
    /// order (`Iterator::sum` starts at a value that adding a partial sum, never −0, leaves
    /// as that partial sum), the tail term by term from `Iterator::sum`'s start on the
    /// weights `tail_w` of the inputs `rest` past the last whole eight, the bias, the ReLU.
    /// Whole arrays, lane by lane: written output by output over the eight sums, this went
    /// through the stack one float at a time (`perf annotate`); as arrays, a pair's score
    /// fell from 8.86 to 4.92 µs a decision (`gvla governor bench`, BENCHMARKS.md, session
    /// 29).
    #[inline(always)]
    fn finish(self, tail_w: &[[f32; BLOCK]], rest: &[f32], b: &[f32], out: &mut [f32]) {
        let mut t = self.0;
        for a in [self.1, self.2, self.3, self.4, self.5, self.6, self.7] {
            add_lanes(&mut t, &a);
        }
        let mut tail = [empty_sum(); BLOCK];
        for (wk, &xk) in tail_w.iter().zip(rest) {
            mac(&mut tail, wk, xk);
        }
        add_lanes(&mut t, &tail);
        for ((o, &tj), &bj) in out.iter_mut().zip(&t).zip(b) {
            *o = (tj + bj).max(0.0);
        }
    }
}

/// `t += a`, lane by lane.
#[inline(always)]
fn add_lanes(t: &mut [f32; BLOCK], a: &[f32; BLOCK]) {
    for (tj, &aj) in t.iter_mut().zip(a) {
        *tj += aj;
    }
}

/// Outputs `16·jb .. 16·jb + 16` of `relu(x Wᵀ + b)` into `out [16]` from `blk`, the
/// block's weights `[in][16]` (see [`blocked`]): lane `j` of every array is output
/// `16·jb + j`, with the operations of [`dot`] on its weight row ([`Partials`]).
#[inline(always)]
fn relu_block(x: &[f32], blk: &[f32], b: &[f32], out: &mut [f32]) {
    let (xs, rest) = x.as_chunks::<LANES>();
    let (ws, _) = blk.as_chunks::<BLOCK>();
    let mut p = Partials::zero();
    for (xc, wc) in xs.iter().zip(ws.chunks_exact(LANES)) {
        p.add_eight(wc, xc);
    }
    p.finish(&ws[xs.len() * LANES..], rest, b, out);
}

/// [`relu_block`] of two inputs of one length at once: each weight vector is read once for
/// both (sixteen accumulators: AVX-512's registers hold them), each input's arithmetic the
/// one it gets alone.
#[inline(always)]
fn relu_block_pair(x: [&[f32]; 2], blk: &[f32], b: &[f32], out: [&mut [f32]; 2]) {
    let [x0, x1] = x;
    let [o0, o1] = out;
    let ((c0, r0), (c1, r1)) = (x0.as_chunks::<LANES>(), x1.as_chunks::<LANES>());
    let (ws, _) = blk.as_chunks::<BLOCK>();
    let (mut p0, mut p1) = (Partials::zero(), Partials::zero());
    for ((e0, e1), wc) in c0.iter().zip(c1).zip(ws.chunks_exact(LANES)) {
        p0.add_eight(wc, e0);
        p1.add_eight(wc, e1);
    }
    let tail_w = &ws[c0.len() * LANES..];
    p0.finish(tail_w, r0, b, o0);
    p1.finish(tail_w, r1, b, o1);
}

/// `a += w · x`, lane by lane (a multiply, then an add: no fused multiply-add).
#[inline(always)]
fn mac(a: &mut [f32; BLOCK], w: &[f32; BLOCK], x: f32) {
    for (aj, &wj) in a.iter_mut().zip(w) {
        *aj += wj * x;
    }
}

/// The start of `Iterator::sum` for `f32` (what an empty tail adds).
#[inline(always)]
fn empty_sum() -> f32 {
    std::iter::empty::<f32>().sum()
}

/// `out = relu(x Wᵀ + b)`: the whole blocks of sixteen outputs from `blocks` (the
/// [`blocked`] weights), the rest one [`dot`] each on the row-major `w`.
#[inline(always)]
fn relu_layer(x: &[f32], w: &[f32], blocks: &[f32], b: &[f32], out: &mut [f32]) {
    let n_in = x.len();
    let whole = blocks.len() / n_in.max(1);
    let per = n_in * BLOCK;
    for ((blk, o), bb) in blocks
        .chunks_exact(per)
        .zip(out.chunks_exact_mut(BLOCK))
        .zip(b.chunks_exact(BLOCK))
    {
        relu_block(x, blk, bb, o);
    }
    for j in whole..b.len() {
        out[j] = (dot(&w[j * n_in..(j + 1) * n_in], x) + b[j]).max(0.0);
    }
}

/// [`relu_layer`] of two inputs at once ([`relu_block_pair`] on the whole blocks).
#[inline(always)]
fn relu_layer_pair(x: [&[f32]; 2], w: &[f32], blocks: &[f32], b: &[f32], out: [&mut [f32]; 2]) {
    let n_in = x[0].len();
    let whole = blocks.len() / n_in.max(1);
    let [o0, o1] = out;
    let outs = o0.chunks_exact_mut(BLOCK).zip(o1.chunks_exact_mut(BLOCK));
    for ((blk, (a, c)), bb) in blocks
        .chunks_exact(n_in * BLOCK)
        .zip(outs)
        .zip(b.chunks_exact(BLOCK))
    {
        relu_block_pair(x, blk, bb, [a, c]);
    }
    for j in whole..b.len() {
        let wj = &w[j * n_in..(j + 1) * n_in];
        o0[j] = (dot(wj, x[0]) + b[j]).max(0.0);
        o1[j] = (dot(wj, x[1]) + b[j]).max(0.0);
    }
}

/// The whole blocks of sixteen outputs of `w [rows][cols]` (row-major), each block
/// `[cols][16]`: a block's weights are one contiguous run, read in order.
fn blocked(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows / BLOCK * BLOCK * cols);
    for jb in 0..rows / BLOCK {
        for k in 0..cols {
            out.extend((0..BLOCK).map(|j| w[(jb * BLOCK + j) * cols + k]));
        }
    }
    out
}

/// Plain f32 weights; `w1`/`b1` already include the input standardisation. `w1`, `w2` are
/// row-major (`nn.Linear`'s: [`FlatMlp::tensors`], the outputs past the last whole block);
/// `w1b`, `w2b` their whole blocks of sixteen outputs ([`blocked`], the scoring layout).
#[derive(Debug, Clone)]
pub(crate) struct FlatMlp {
    pub d: usize,
    pub h: usize,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    w3: Vec<f32>,
    b3: f32,
    w1b: Vec<f32>,
    w2b: Vec<f32>,
}

fn v(t: &Tensor) -> Result<Vec<f32>, GovernorError> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

impl FlatMlp {
    /// Folds z = (x − μ)/σ into fc1: W1' = W1 / σ (per column), b1' = b1 − W1' μ.
    pub fn fold(t: &MlpTensors, mean: &[f32], std: &[f32]) -> Result<Self, GovernorError> {
        let (h, d) = t.w1.dims2()?;
        let (w1, b1) = (v(&t.w1)?, v(&t.b1)?);
        let mut w1f = vec![0.0f32; h * d];
        let mut b1f = vec![0.0f32; h];
        for i in 0..h {
            let mut shift = 0.0f64;
            for j in 0..d {
                let w = w1[i * d + j] / std[j];
                w1f[i * d + j] = w;
                shift += f64::from(w) * f64::from(mean[j]);
            }
            b1f[i] = (f64::from(b1[i]) - shift) as f32;
        }
        let w2 = v(&t.w2)?;
        Ok(Self {
            d,
            h,
            w1b: blocked(&w1f, h, d),
            w2b: blocked(&w2, h, h),
            w1: w1f,
            b1: b1f,
            w2,
            b2: v(&t.b2)?,
            w3: v(&t.w3)?,
            b3: v(&t.b3)?.first().copied().unwrap_or(0.0),
        })
    }

    /// The logit f_φ(x) of one raw (unstandardised) embedding.
    pub fn logit(&self, x: &[f32]) -> Result<f32, GovernorError> {
        if x.len() != self.d {
            return Err(GovernorError::InputDim {
                len: x.len(),
                expected: self.d,
            });
        }
        Ok(pulp::Arch::new().dispatch(Logit { mlp: self, x }))
    }

    /// [`FlatMlp::logit`] of an input of the right length, inside the dispatch.
    #[inline(always)]
    fn logit_in(&self, x: &[f32]) -> f32 {
        let (mut h1, mut h2) = (vec![0f32; self.h], vec![0f32; self.h]);
        relu_layer(x, &self.w1, &self.w1b, &self.b1, &mut h1);
        relu_layer(&h1, &self.w2, &self.w2b, &self.b2, &mut h2);
        dot(&self.w3, &h2) + self.b3
    }

    /// [`FlatMlp::logit`] of every input, in order, each with the bits it gets alone: two
    /// at a time where the unit has AVX-512 (a block's weights read once for both: the
    /// online batch scores an admission group this way), else one at a time. An input of
    /// the wrong length gets its own error; the others are scored.
    pub fn logits_each(&self, xs: &[&[f32]]) -> Vec<Result<f32, GovernorError>> {
        let ok: Vec<&[f32]> = xs.iter().copied().filter(|x| x.len() == self.d).collect();
        let z = pulp::Arch::new().dispatch(Logits { mlp: self, xs: &ok });
        let mut out: Vec<Result<f32, GovernorError>> = xs
            .iter()
            .map(|x| match x.len() == self.d {
                true => Ok(f32::NAN),
                false => Err(GovernorError::InputDim {
                    len: x.len(),
                    expected: self.d,
                }),
            })
            .collect();
        for (slot, zi) in out.iter_mut().filter(|r| r.is_ok()).zip(z) {
            *slot = Ok(zi);
        }
        out
    }

    /// [`FlatMlp::logit_in`] of two inputs at once ([`relu_layer_pair`]).
    #[inline(always)]
    fn logit_pair_in(&self, x: [&[f32]; 2]) -> [f32; 2] {
        let mut buf = vec![0f32; 4 * self.h];
        let (h1, h2) = buf.split_at_mut(2 * self.h);
        let (h1a, h1b) = h1.split_at_mut(self.h);
        let (h2a, h2b) = h2.split_at_mut(self.h);
        relu_layer_pair(x, &self.w1, &self.w1b, &self.b1, [&mut *h1a, &mut *h1b]);
        let h1 = [&*h1a, &*h1b];
        relu_layer_pair(h1, &self.w2, &self.w2b, &self.b2, [&mut *h2a, &mut *h2b]);
        [dot(&self.w3, h2a) + self.b3, dot(&self.w3, h2b) + self.b3]
    }

    /// Folded weights as candle tensors, for batch scoring of raw embeddings.
    pub fn tensors(&self) -> Result<MlpTensors, GovernorError> {
        let dev = Device::Cpu;
        Ok(MlpTensors {
            w1: Tensor::from_slice(&self.w1, (self.h, self.d), &dev)?,
            b1: Tensor::from_slice(&self.b1, self.h, &dev)?,
            w2: Tensor::from_slice(&self.w2, (self.h, self.h), &dev)?,
            b2: Tensor::from_slice(&self.b2, self.h, &dev)?,
            w3: Tensor::from_slice(&self.w3, (1, self.h), &dev)?,
            b3: Tensor::from_slice(&[self.b3], 1, &dev)?,
        })
    }
}

/// [`FlatMlp::logit_in`] as `pulp`'s dispatch runs it: compiled for the detected vector unit
/// (the kernel inlines into `with_simd`, so its array loops vectorise at that width).
struct Logit<'a> {
    mlp: &'a FlatMlp,
    x: &'a [f32],
}

impl pulp::WithSimd for Logit<'_> {
    type Output = f32;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> f32 {
        self.mlp.logit_in(self.x)
    }
}

/// [`FlatMlp::logits_each`] inside the dispatch. Pairs only with AVX-512: their sixteen
/// 16-float accumulators are thirty-two AVX2 registers, twice what AVX2 has.
struct Logits<'a> {
    mlp: &'a FlatMlp,
    xs: &'a [&'a [f32]],
}

impl pulp::WithSimd for Logits<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> Vec<f32> {
        let Logits { mlp, xs } = self;
        let mut out = Vec::with_capacity(xs.len());
        let mut i = 0;
        if wide_registers() {
            while i + 2 <= xs.len() {
                out.extend(mlp.logit_pair_in([xs[i], xs[i + 1]]));
                i += 2;
            }
        }
        // A loop, not a closure: a closure would be compiled apart, for the baseline.
        for x in &xs[i..] {
            out.push(mlp.logit_in(x));
        }
        out
    }
}

/// Whether the CPU has AVX-512's thirty-two vector registers.
fn wide_registers() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-output loops the blocks replaced: one [`dot`] per hidden unit, row-major.
    fn per_output(m: &FlatMlp, x: &[f32]) -> f32 {
        let layer = |w: &[f32], b: &[f32], x: &[f32]| -> Vec<f32> {
            (0..b.len())
                .map(|i| (dot(&w[i * x.len()..(i + 1) * x.len()], x) + b[i]).max(0.0))
                .collect()
        };
        let h1 = layer(&m.w1, &m.b1, x);
        let h2 = layer(&m.w2, &m.b2, &h1);
        dot(&m.w3, &h2) + m.b3
    }

    fn values(n: usize, seed: u64) -> Vec<f32> {
        (0..n as u64)
            .map(|i| {
                let h = (i + seed).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
                (h as f32 / (1u64 << 23) as f32 - 1.0) * 0.5
            })
            .collect()
    }

    fn mlp(d: usize, h: usize) -> FlatMlp {
        let dev = Device::Cpu;
        let t = |n: usize, seed: u64, shape: (usize, usize)| {
            Tensor::from_vec(values(n, seed), shape, &dev).unwrap()
        };
        let raw = MlpTensors {
            w1: t(h * d, 1, (h, d)),
            b1: t(h, 2, (1, h)).flatten_all().unwrap(),
            w2: t(h * h, 3, (h, h)),
            b2: t(h, 4, (1, h)).flatten_all().unwrap(),
            w3: t(h, 5, (1, h)),
            b3: t(1, 6, (1, 1)).flatten_all().unwrap(),
        };
        let mean = values(d, 7);
        let std: Vec<f32> = values(d, 8).iter().map(|s| 1.0 + s.abs()).collect();
        FlatMlp::fold(&raw, &mean, &std).unwrap()
    }

    /// Every bit of the per-output loops, at the demo's shape and at widths with partial
    /// blocks and inputs past the last whole eight, on the dispatched unit and (inlined
    /// into this test's baseline code) on plain SSE2.
    #[test]
    fn blocks_give_the_bits_of_the_per_output_loops() {
        for (d, h) in [(96, 256), (13, 37), (8, 16), (5, 3)] {
            let m = mlp(d, h);
            for seed in 0..20 {
                let x: Vec<f32> = values(d, 100 + seed).iter().map(|v| v * 6.0).collect();
                let want = per_output(&m, &x).to_bits();
                assert_eq!(
                    m.logit(&x).unwrap().to_bits(),
                    want,
                    "d {d} h {h} seed {seed}"
                );
                assert_eq!(m.logit_in(&x).to_bits(), want, "baseline, d {d} h {h}");
            }
        }
    }

    /// Two at a time, every logit has the bits of the same input alone, at every group
    /// size (odd ones leave one input to the single path) and shape.
    #[test]
    fn inputs_scored_together_get_the_bits_they_get_alone() {
        for (d, h) in [(96, 256), (13, 37), (8, 16), (5, 3)] {
            let m = mlp(d, h);
            let xs: Vec<Vec<f32>> = (0..7)
                .map(|s| values(d, 300 + s).iter().map(|v| v * 5.0).collect())
                .collect();
            for n in 0..=xs.len() {
                let refs: Vec<&[f32]> = xs[..n].iter().map(Vec::as_slice).collect();
                let got = m.logits_each(&refs);
                assert_eq!(got.len(), n);
                for (i, (z, x)) in got.iter().zip(&refs).enumerate() {
                    let want = per_output(&m, x).to_bits();
                    let z = z.as_ref().unwrap();
                    assert_eq!(z.to_bits(), want, "d {d} h {h} group {n} input {i}");
                }
            }
        }
    }

    /// A wrong input length is an error naming both lengths.
    #[test]
    fn a_wrong_length_is_an_error() {
        let m = mlp(8, 16);
        let err = m.logit(&[0.0; 7]).unwrap_err().to_string();
        assert!(err.contains('7') && err.contains('8'), "{err}");
        let (good, bad) = ([0.0; 8], [0.0; 7]);
        let got = m.logits_each(&[&good, &bad, &good]);
        assert_eq!(
            got[0].as_ref().unwrap().to_bits(),
            m.logit(&good).unwrap().to_bits()
        );
        assert_eq!(
            got[2].as_ref().unwrap().to_bits(),
            m.logit(&good).unwrap().to_bits()
        );
        let err = got[1].as_ref().unwrap_err().to_string();
        assert!(err.contains('7') && err.contains('8'), "{err}");
    }

    #[test]
    fn a_block_holds_sixteen_outputs_input_by_input() {
        let (rows, cols) = (35, 3);
        let w: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
        let b = blocked(&w, rows, cols);
        assert_eq!(b.len(), 2 * 16 * cols, "two whole blocks");
        // Block 1, input 2, output 16 + 5: row 21, column 2.
        assert_eq!(b[16 * cols + 2 * 16 + 5], w[21 * cols + 2]);
    }
}
