//! One query's causal attention over a row's cached keys and values (the row decoder's
//! attention, `rows.rs`), in the 8-lane vectors of `ops::lanes`.
//!
//! Why vectors: written per head over slices and left to the compiler, the probability-
//! weighted sum of the values kept its output in memory (a store and a reload per key) and,
//! at the `full` preset's head width of 24, ran 4 floats wide; with the scores' dot products
//! it was most of a served slow decision (`perf annotate`, BENCHMARKS.md, session 19). Here
//! the output stays in registers, up to eight vectors of it (several heads) per pass over
//! the keys, so each key's values are loaded once per pass (where the unit has AVX-512, up
//! to twelve 16-float registers, `wide.rs`: the full preset's 96 columns in one pass). The
//! scores come eight keys at a
//! time (sixteen, one AVX-512 register, where the unit has it), one key per lane, from the
//! cache's key blocks (`row_kv`), and the softmax's `exp` is `ops::expf` over the whole row
//! of scores, vectorised: key by key, the dots' sums across lanes and one libm call per score
//! were the larger part of a served decision's attention (`perf`, BENCHMARKS.md, session 21).
//!
//! **The bits of the scalar code**: every output element is `0 + w₀v₀ + w₁v₁ + …` over the
//! keys in order (`w` = the probability, rounded once), every score the fixed-order
//! `lanes::dot` times the scale, and the softmax the one of `ops::softmax_last_dim` (max,
//! `exp`, a sequential sum, a scale by the inverse) — the order of the per-head loops this
//! replaced; a test compares every bit with them. Head widths that are not whole vectors
//! take scalar loops for the values.

use super::row_kv::{Cached, KEY_BLOCK};
use crate::model::ops::exp_shifted;
#[cfg(target_arch = "x86_64")]
use crate::model::ops::exp_shifted_v4;
use crate::model::ops::lanes::{self, Lanes, LanesFn};

/// Floats per vector.
const W: usize = 8;
/// Output vectors one pass over the keys holds in registers (AVX2 has sixteen: eight
/// accumulators leave room for the values and the broadcast weights).
const MAX_VECS: usize = 8;
// A key block is two vectors wide (`row_kv`): a block's scores are two vectors, or one
// AVX-512 register.
const _: () = assert!(KEY_BLOCK == 2 * W);

/// Causal attention of one query `q [d]` over a row's cached positions `kv` (all of them:
/// the query is the last token), head by head, into `out [d]`; from outside a vector kernel
/// (the candle path of `rows.rs`).
pub(super) fn attend(q: &[f32], kv: Cached<'_>, nh: usize, scale: f32, out: &mut [f32]) {
    let arch = pulp::Arch::new();
    lanes::dispatch(
        arch,
        Attend {
            q,
            kv,
            nh,
            scale,
            out,
        },
    );
}

/// [`attend`] as a [`LanesFn`].
struct Attend<'a> {
    q: &'a [f32],
    kv: Cached<'a>,
    nh: usize,
    scale: f32,
    out: &'a mut [f32],
}

impl LanesFn for Attend<'_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self, l: L) {
        attend_in(
            l,
            self.q,
            self.kv,
            self.nh,
            self.scale,
            self.out,
            &mut Vec::new(),
        );
    }
}

/// [`attend`] inside a vector kernel (the slice step's). `scratch` holds the scores and
/// probabilities; the caller keeps it across calls (one per step, not two allocations per
/// row, position and layer: with their zero fills they were some 3 % of a batched
/// server's time, `perf`, BENCHMARKS.md, session 23). Its contents are not read.
#[inline(always)]
pub(super) fn attend_in<L: Lanes>(
    l: L,
    q: &[f32],
    kv: Cached<'_>,
    nh: usize,
    scale: f32,
    out: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let d = q.len();
    let dh = d / nh;
    let t = kv.t;
    if t == 0 || dh == 0 {
        // No keys: the per-head loops left each head's output at its zero fill.
        out.fill(0.0);
        return;
    }
    let (p, tp) = probabilities(l, q, kv, nh, scale, scratch);
    #[cfg(target_arch = "x86_64")]
    if let Some(v4) = l.v4() {
        if d.is_multiple_of(2 * W) && dh.is_multiple_of(W) {
            wide::weighted_values(v4, p, kv.values, (d, dh), (t, tp), out);
            return;
        }
    }
    if !dh.is_multiple_of(W) {
        weighted_values_scalar(p, kv.values, d, dh, (t, tp), out);
        return;
    }
    let mut c0 = 0;
    while c0 < d {
        let nv = ((d - c0) / W).min(MAX_VECS);
        let pass = Pass {
            p,
            values: kv.values,
            d,
            dh,
            t,
            tp,
            c0,
        };
        match nv {
            8 => pass.weighted_values::<L, 8>(l, out),
            7 => pass.weighted_values::<L, 7>(l, out),
            6 => pass.weighted_values::<L, 6>(l, out),
            5 => pass.weighted_values::<L, 5>(l, out),
            4 => pass.weighted_values::<L, 4>(l, out),
            3 => pass.weighted_values::<L, 3>(l, out),
            2 => pass.weighted_values::<L, 2>(l, out),
            _ => pass.weighted_values::<L, 1>(l, out),
        }
        c0 += nv * W;
    }
}

/// Each head's softmax probabilities over the `t` cached keys, `[nh][tp]` with `tp` the
/// keys in whole blocks (entries from `t` on are not probabilities), and `tp`; in
/// `scratch`, which grows to `2·nh·tp + nh` (the scores, the probabilities, the heads'
/// sums) and is
/// otherwise reused as it is: every score is written before it is read, and nothing reads
/// the probabilities' entries from `t` on.
#[inline(always)]
fn probabilities<'s, L: Lanes>(
    l: L,
    q: &[f32],
    kv: Cached<'_>,
    nh: usize,
    scale: f32,
    scratch: &'s mut Vec<f32>,
) -> (&'s [f32], usize) {
    let (d, t) = (q.len(), kv.t);
    let dh = d / nh;
    let tp = t.div_ceil(KEY_BLOCK) * KEY_BLOCK;
    if scratch.len() < 2 * nh * tp + nh {
        scratch.resize(2 * nh * tp + nh, 0.0);
    }
    let (s, rest) = scratch[..2 * nh * tp + nh].split_at_mut(nh * tp);
    let (p, sums) = rest.split_at_mut(nh * tp);
    #[cfg(target_arch = "x86_64")]
    let v4 = l.v4();
    // Heads outside, blocks inside: a head's broadcast query stays in registers.
    for (h, (qh, sh)) in q.chunks_exact(dh).zip(s.chunks_exact_mut(tp)).enumerate() {
        for (blk, out) in kv
            .keys
            .chunks_exact(d * KEY_BLOCK)
            .zip(sh.chunks_exact_mut(KEY_BLOCK))
        {
            let (dims, _) = blk.as_chunks::<KEY_BLOCK>();
            let kh = &dims[h * dh..(h + 1) * dh];
            #[cfg(target_arch = "x86_64")]
            if let Some(v4) = v4 {
                wide::block_scores(v4, qh, kh, scale, out);
                continue;
            }
            for (half, o) in out.chunks_exact_mut(W).enumerate() {
                let v = block_scores(l, qh, kh, half);
                o.copy_from_slice(&l.array(l.mul(v, l.splat(scale))));
            }
        }
    }
    for (sh, ph) in s.chunks_exact_mut(tp).zip(p.chunks_exact_mut(tp)) {
        let m = max_of(l, &sh[..t]);
        #[cfg(target_arch = "x86_64")]
        if let Some(v4) = l.v4() {
            // The last block's padding scores set to the max (e^0, never a special case),
            // so the whole blocks take the vector exp: the scalar tail of up to seven
            // scores per head was some 2 % of a slow decision (`perf annotate`,
            // BENCHMARKS.md, session 28). Entries from `t` on are never read.
            sh[t..].fill(m);
            exp_shifted_v4(v4, sh, m, ph);
            continue;
        }
        exp_shifted(&sh[..t], m, &mut ph[..t]);
    }
    sums_in_key_order(p, tp, t, sums);
    for (h, &sum) in sums.iter().enumerate() {
        let inv = 1.0 / sum;
        for pj in &mut p[h * tp..h * tp + t] {
            *pj *= inv;
        }
    }
    (&*p, tp)
}

/// One head's scores of half a key block (its keys `8·half ..`), one per lane, unscaled:
/// per key the arithmetic of `lanes::dot` (lane `ln` of the dot is the chain `0 + q_ln·k_ln
/// + q_{ln+8}·k_{ln+8} + …` over the whole vectors of the head, the lanes then summed in
/// order, then the dimensions past the last whole vector one by one), so each lane holds
/// that dot's bits. `kh` holds the head's dimensions of the block, one array per dimension.
#[inline(always)]
fn block_scores<L: Lanes>(l: L, qh: &[f32], kh: &[[f32; KEY_BLOCK]], half: usize) -> L::V {
    let whole = qh.len() / W * W;
    let k = |i: usize| l.load(&kh[i].as_chunks::<W>().0[half]);
    let mut s = l.splat(0.0);
    for ln in 0..W {
        let mut a = l.splat(0.0);
        for i in (ln..whole).step_by(W) {
            a = l.mul_acc(a, l.splat(qh[i]), k(i));
        }
        // `lanes::dot` sums its lanes from −0.0, and −0.0 + a is a: the first lane starts.
        s = if ln == 0 { a } else { l.add(s, a) };
    }
    for (i, &qi) in qh.iter().enumerate().skip(whole) {
        s = l.mul_acc(s, l.splat(qi), k(i));
    }
    s
}

/// The value of `x.iter().fold(−∞, f32::max)` (the max of the scores; exact in any order
/// but for the sign of a zero max, which no `e^(s − m)` sees; NaN skipped as `f32::max`
/// skips it: the vector `max` returns its second operand, the running max, at a NaN).
#[inline(always)]
fn max_of<L: Lanes>(l: L, x: &[f32]) -> f32 {
    let (whole, rest) = x.as_chunks::<W>();
    let mut m = l.splat(f32::NEG_INFINITY);
    for c in whole {
        m = l.max(l.load(c), m);
    }
    l.array(m)
        .into_iter()
        .chain(rest.iter().copied())
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Each head's sum of its `t` probabilities into `sums [nh]`, `0 + p₀ + p₁ + …` in key
/// order (the scalar loop's), four heads' chains at a time so they overlap.
#[inline(always)]
fn sums_in_key_order(p: &[f32], tp: usize, t: usize, sums: &mut [f32]) {
    let nh = sums.len();
    let mut h = 0;
    while h + 4 <= nh {
        sums[h..h + 4].copy_from_slice(&four_head_sums(&p[h * tp..], tp, t));
        h += 4;
    }
    for (h, s) in sums.iter_mut().enumerate().skip(h) {
        *s = p[h * tp..h * tp + t].iter().fold(0f32, |s, &x| s + x);
    }
}

/// The sums of [`sums_in_key_order`] for the four heads from the start of `p`. Each head's
/// running sum is a local of the loop, not an array element: kept in an array indexed in
/// the loop, each add went through a stack store and reload (`perf annotate`, BENCHMARKS.md,
/// session 23), lengthening the chain the sum's key order makes sequential.
#[inline(always)]
fn four_head_sums(p: &[f32], tp: usize, t: usize) -> [f32; 4] {
    let head = |k: usize| &p[k * tp..k * tp + t];
    let (mut s0, mut s1, mut s2, mut s3) = (0f32, 0f32, 0f32, 0f32);
    for (((&p0, &p1), &p2), &p3) in head(0).iter().zip(head(1)).zip(head(2)).zip(head(3)) {
        s0 += p0;
        s1 += p1;
        s2 += p2;
        s3 += p3;
    }
    [s0, s1, s2, s3]
}

/// One pass over the keys for the output columns from `c0` on: the probabilities `p`
/// (`[nh][tp]`, the first `t` of each head's), the values `[t, d]`, the head width `dh`;
/// `c0` and `dh` whole vectors.
struct Pass<'a> {
    p: &'a [f32],
    values: &'a [f32],
    d: usize,
    dh: usize,
    t: usize,
    tp: usize,
    c0: usize,
}

impl Pass<'_> {
    /// `out[c0 .. c0 + NV·8] = Σ_j p[head][j] · v_j` over the keys in order, the `NV`
    /// output vectors in registers.
    #[inline(always)]
    fn weighted_values<L: Lanes, const NV: usize>(&self, l: L, out: &mut [f32]) {
        let Self {
            p,
            values,
            d,
            dh,
            t,
            tp,
            c0,
        } = *self;
        let heads: [&[f32]; NV] = std::array::from_fn(|c| {
            let h = (c0 + c * W) / dh;
            &p[h * tp..h * tp + t]
        });
        let mut acc = [l.splat(0.0); NV];
        for (j, vr) in values.chunks_exact(d).enumerate() {
            let (vc, _) = vr[c0..c0 + NV * W].as_chunks::<W>();
            for ((a, v), ph) in acc.iter_mut().zip(vc).zip(&heads) {
                *a = l.mul_acc(*a, l.splat(ph[j]), l.load(v));
            }
        }
        for (c, a) in acc.iter().enumerate() {
            let o = c0 + c * W;
            out[o..o + W].copy_from_slice(&l.array(*a));
        }
    }
}

/// [`Pass::weighted_values`] one head and element at a time, for head widths that are not whole
/// vectors (the same sums).
fn weighted_values_scalar(
    p: &[f32],
    values: &[f32],
    d: usize,
    dh: usize,
    (t, tp): (usize, usize),
    out: &mut [f32],
) {
    for (h, oh) in out.chunks_exact_mut(dh).enumerate() {
        oh.fill(0.0);
        for (j, &w) in p[h * tp..h * tp + t].iter().enumerate() {
            for (o, &v) in oh
                .iter_mut()
                .zip(&values[j * d + h * dh..j * d + (h + 1) * dh])
            {
                *o += w * v;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod wide;

#[cfg(test)]
mod tests {
    use super::super::row_kv::LayerKv;
    use super::*;
    use crate::model::ops::expf;
    use crate::model::ops::lanes::{self, LanesFn};

    /// The cache of token-major `keys` and `values` (`[T, d]`).
    fn cache(keys: &[f32], values: &[f32], d: usize) -> LayerKv {
        let mut kv = LayerKv::default();
        for (k, v) in keys.chunks_exact(d).zip(values.chunks_exact(d)) {
            kv.push(k, v);
        }
        kv
    }

    /// The per-head loops this module replaced (session 18's `rows::attend`), verbatim in
    /// their arithmetic (`exp` as `ops::expf`, libm's bits on glibc — its own test): the
    /// reference every bit is compared with.
    fn reference(q: &[f32], keys: &[f32], values: &[f32], nh: usize, scale: f32, out: &mut [f32]) {
        let d = q.len();
        let dh = d / nh;
        let t = keys.len() / d;
        let dot = |a: &[f32], b: &[f32]| {
            let mut acc = [0f32; 8];
            let (mut ca, mut cb) = (a.chunks_exact(8), b.chunks_exact(8));
            for (x, y) in (&mut ca).zip(&mut cb) {
                for l in 0..8 {
                    acc[l] += x[l] * y[l];
                }
            }
            let mut s = acc.iter().sum::<f32>();
            for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
                s += x * y;
            }
            s
        };
        let mut p = vec![0f32; t];
        for h in 0..nh {
            let qh = &q[h * dh..(h + 1) * dh];
            for (j, pj) in p.iter_mut().enumerate() {
                *pj = dot(qh, &keys[j * d + h * dh..j * d + (h + 1) * dh]) * scale;
            }
            let m = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0f32;
            for pj in p.iter_mut() {
                *pj = expf(*pj - m);
                sum += *pj;
            }
            let inv = 1.0 / sum;
            let oh = &mut out[h * dh..(h + 1) * dh];
            oh.fill(0.0);
            for (j, pj) in p.iter().enumerate() {
                let w = pj * inv;
                for (o, &v) in oh
                    .iter_mut()
                    .zip(&values[j * d + h * dh..j * d + (h + 1) * dh])
                {
                    *o += w * v;
                }
            }
        }
    }

    #[derive(Clone)]
    struct Check;

    impl LanesFn for Check {
        type Output = ();

        fn run<L: Lanes>(self, l: L) {
            // (d, heads): the full preset (dh 24), width 128 (dh 32), a head wider than eight
            // vectors (dh 80), thirteen AVX-512 registers each spanning two heads (two
            // passes), one head of 8, and head widths that are not whole vectors.
            // One scratch for every call, starting as NaN: what earlier calls left in it
            // (other widths, longer rows) must not reach an output.
            let scratch = &mut vec![f32::NAN; 4096];
            for (d, nh) in [
                (96, 4),
                (128, 4),
                (160, 2),
                (208, 26),
                (8, 1),
                (36, 3),
                (10, 2),
            ] {
                for t in [1, 2, 7, 33, 130] {
                    let val = |i: usize, m: usize| ((i * m) % 23) as f32 * 0.19 - 2.1;
                    let q: Vec<f32> = (0..d).map(|i| val(i, 7)).collect();
                    let keys: Vec<f32> = (0..t * d).map(|i| val(i, 5)).collect();
                    let values: Vec<f32> = (0..t * d).map(|i| val(i, 11)).collect();
                    let scale = 1.0 / ((d / nh) as f32).sqrt();
                    let (mut got, mut want) = (vec![f32::NAN; d], vec![f32::NAN; d]);
                    let kv = cache(&keys, &values, d);
                    attend_in(l, &q, kv.prefix(d, t), nh, scale, &mut got, scratch);
                    // A prefix of a longer cache reads only its own positions.
                    let mut longer = keys.clone();
                    longer.extend((0..3 * d).map(|i| val(i, 3)));
                    let mut more = values.clone();
                    more.extend((0..3 * d).map(|i| val(i, 13)));
                    let mut got_prefix = vec![f32::NAN; d];
                    let kv2 = cache(&longer, &more, d);
                    attend_in(l, &q, kv2.prefix(d, t), nh, scale, &mut got_prefix, scratch);
                    reference(&q, &keys, &values, nh, scale, &mut want);
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&got), bits(&want), "d {d} heads {nh} T {t}");
                    assert_eq!(
                        bits(&got_prefix),
                        bits(&want),
                        "prefix: d {d} heads {nh} T {t}"
                    );
                }
            }
        }
    }

    /// Every output bit equals the per-head scalar loops', on plain arrays and (where the
    /// CPU has them) AVX2 registers, at head widths of whole vectors and not.
    #[test]
    fn vector_attention_gives_the_bits_of_the_per_head_loops() {
        lanes::on_every_unit(Check);
        let (q, kv) = (vec![0.5f32; 96], vec![0.25f32; 96 * 3]);
        let (mut a, mut b) = (vec![0f32; 96], vec![0f32; 96]);
        attend(&q, cache(&kv, &kv, 96).prefix(96, 3), 4, 0.2, &mut a);
        reference(&q, &kv, &kv, 4, 0.2, &mut b);
        assert_eq!(a, b);
    }
}
