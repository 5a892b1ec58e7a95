//! One row's cached keys and values (the row decoder's, `rows.rs`), per layer: values
//! token-major `[T, d]`, keys in blocks of [`KEY_BLOCK`] positions, each block
//! dimension-major `[d][KEY_BLOCK]`.
//!
//! Why keys in blocks: the attention's scores (`row_attention`) are one dot product per key
//! and head, each ending in a sum across its eight lanes; taken key by key, those sums and
//! the scalar stores were most of a served decision's attention (`perf`, BENCHMARKS.md,
//! session 21). With a block's keys side by side per dimension, a block's scores are vectors'
//! worth of the same lane-by-lane products and the same lane-order sums, one key per vector
//! lane: the same arithmetic per key, so the same bits, with no sum across lanes.
//!
//! Why sixteen: one dimension of a block is one AVX-512 register (two 8-lane vectors where
//! the unit has only AVX2), so on AVX-512 a block's scores take half the instructions of two
//! 8-key blocks (BENCHMARKS.md, session 27).

/// Positions per key block: one 16-float vector (or two 8-lane ones) holds one dimension of
/// a block's keys.
pub(super) const KEY_BLOCK: usize = 16;

/// One layer's keys (blocked, module doc) and values of one row.
#[derive(Debug, Clone, Default, PartialEq)]
pub(super) struct LayerKv {
    keys: Vec<f32>,
    values: Vec<f32>,
}

impl LayerKv {
    /// Appends one position's key and value (`[d]` each).
    pub(super) fn push(&mut self, k: &[f32], v: &[f32]) {
        let d = k.len();
        let p = self.values.len().checked_div(d).unwrap_or(0);
        let slot = p % KEY_BLOCK;
        if slot == 0 {
            self.keys.resize(self.keys.len() + d * KEY_BLOCK, 0.0);
        }
        let base = (p / KEY_BLOCK) * d * KEY_BLOCK + slot;
        for (i, &x) in k.iter().enumerate() {
            self.keys[base + i * KEY_BLOCK] = x;
        }
        self.values.extend_from_slice(v);
    }

    /// Room for `n` more positions (`d` wide), so appending them reallocates nothing.
    fn reserve(&mut self, d: usize, n: usize) {
        let p = self.values.len().checked_div(d).unwrap_or(0);
        self.values.reserve(n * d);
        let blocks = (p + n).div_ceil(KEY_BLOCK) * d * KEY_BLOCK;
        self.keys.reserve(blocks.saturating_sub(self.keys.len()));
    }

    /// The first `t` positions (all of them at most).
    pub(super) fn prefix(&self, d: usize, t: usize) -> Cached<'_> {
        let t = t.min(self.values.len().checked_div(d).unwrap_or(0));
        Cached {
            keys: &self.keys[..t.div_ceil(KEY_BLOCK) * d * KEY_BLOCK],
            values: &self.values[..t * d],
            t,
        }
    }

    /// Drops every position from `len` on; the freed slots of the last block are zeroed, so
    /// two caches of the same positions are equal.
    fn truncate(&mut self, d: usize, len: usize) {
        self.values.truncate(len * d);
        self.keys.truncate(len.div_ceil(KEY_BLOCK) * d * KEY_BLOCK);
        let used = len % KEY_BLOCK;
        if used > 0 {
            let last = self.keys.len() - d * KEY_BLOCK;
            for dim in self.keys[last..].chunks_exact_mut(KEY_BLOCK) {
                dim[used..].fill(0.0);
            }
        }
    }
}

/// A row's first `t` cached positions of one layer, as the attention reads them: `keys`
/// whole blocks (the last one's slots from `t` on are not positions), `values [t, d]`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Cached<'a> {
    pub(super) keys: &'a [f32],
    pub(super) values: &'a [f32],
    pub(super) t: usize,
}

/// One row's keys and values per layer ([`LayerKv`]).
#[derive(Debug, Clone, Default)]
pub struct RowKv {
    layers: Vec<LayerKv>,
    len: usize,
    /// The prefill this cache came from (0: none) and how many of its positions are still
    /// that prefill's: clones keep both, a truncation shortens the count, appends leave it.
    origin: u64,
    sealed: usize,
}

/// Where a cache's positions come from: the first `len` positions of prefill `origin`, so
/// two caches of the same lineage hold the same bits (the decoder steps such rows once,
/// `vla::decode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Lineage {
    origin: u64,
    len: usize,
}

/// Origins handed out so far: each prefill's caches get their own.
static ORIGINS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

impl RowKv {
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends one position's key and value to layer `li` (the layers fill in order).
    pub(super) fn append(&mut self, li: usize, k: &[f32], v: &[f32]) {
        if self.layers.len() <= li {
            self.layers.push(LayerKv::default());
        }
        self.layers[li].push(k, v);
    }

    /// Layer `li`'s positions so far (empty before its first [`RowKv::append`]); `d` is the
    /// model width.
    pub(super) fn layer(&self, li: usize, d: usize) -> Cached<'_> {
        self.prefix(li, d, usize::MAX)
    }

    /// Layer `li`'s first `t` positions (all of them at most).
    pub(super) fn prefix(&self, li: usize, d: usize, t: usize) -> Cached<'_> {
        self.layers
            .get(li)
            .map_or(Cached::default(), |l| l.prefix(d, t))
    }

    /// Room for `n` more positions in every layer (`d` the model width): a decoder that
    /// knows its longest continuation reserves it once, instead of the caches doubling as
    /// they grow (a slow decision's chains start from clones with no room at all; their
    /// growth was some 2 % of a slow decision, `perf`, BENCHMARKS.md, session 28).
    pub fn reserve(&mut self, d: usize, n: usize) {
        for l in &mut self.layers {
            l.reserve(d, n);
        }
    }

    /// Marks every position so far as this cache's own prefill (a fresh origin): clones of
    /// it are of one [`Lineage`] until they are appended to.
    pub(super) fn seal(&mut self) {
        self.origin = ORIGINS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.sealed = self.len;
    }

    /// The cache's lineage while it holds only positions of its prefill (after a
    /// truncation, a prefix of them); `None` once appended to, or when never sealed.
    pub fn lineage(&self) -> Option<Lineage> {
        (self.origin != 0 && self.len <= self.sealed).then_some(Lineage {
            origin: self.origin,
            len: self.len,
        })
    }

    /// Appends the last position of `twin`, a cache one position longer that held the same
    /// positions as this one before it: its keys and values per layer, copied, so the
    /// bits of stepping this cache with the token `twin` was stepped with.
    pub fn push_last_of(&mut self, twin: &RowKv) -> candle_core::Result<()> {
        if twin.len != self.len + 1 || twin.layers.len() < self.layers.len() {
            candle_core::bail!(
                "a cache of {} positions cannot take the last of one of {}",
                self.len,
                twin.len
            );
        }
        let (d, p) = (twin.width(), self.len);
        let mut key = vec![0.0; d];
        for (li, l) in twin.layers.iter().enumerate() {
            let base = (p / KEY_BLOCK) * d * KEY_BLOCK + p % KEY_BLOCK;
            for (i, k) in key.iter_mut().enumerate() {
                *k = l.keys[base + i * KEY_BLOCK];
            }
            self.append(li, &key, &l.values[p * d..]);
        }
        self.advance(1);
        Ok(())
    }

    /// The model width, from the values held (0 when empty).
    fn width(&self) -> usize {
        self.layers
            .first()
            .map_or(0, |l| l.values.len().checked_div(self.len).unwrap_or(0))
    }

    /// Counts the `n` positions every layer has just appended.
    pub(super) fn advance(&mut self, n: usize) {
        self.len += n;
    }

    /// Drops every position from `len` on (e.g. the fast instruction before l_s).
    pub fn truncate(&mut self, len: usize) {
        if len >= self.len {
            return;
        }
        let d = self.width();
        for l in &mut self.layers {
            l.truncate(d, len);
        }
        self.len = len;
        self.sealed = self.sealed.min(len);
    }
}

#[cfg(test)]
use crate::model::ops::same_bits;

#[cfg(test)]
impl RowKv {
    /// Forgets the cache's lineage, as if it had not come from a prefill.
    pub(crate) fn unseal(&mut self) {
        self.origin = 0;
    }

    /// Whether two caches hold the same positions, bit for bit (lineage aside).
    pub(crate) fn same_positions(&self, other: &RowKv) -> bool {
        self.len == other.len
            && self.layers.len() == other.layers.len()
            && self
                .layers
                .iter()
                .zip(&other.layers)
                .all(|(a, b)| same_bits(&a.keys, &b.keys) && same_bits(&a.values, &b.values))
    }
}

#[cfg(test)]
impl super::KvCache {
    /// The cache of a batch `[B, heads, T, d_head]` as one [`RowKv`] per row (inference
    /// prefills on rows directly; the tests compare that prefill with candle's through it).
    pub(crate) fn rows(&self) -> candle_core::Result<Vec<RowKv>> {
        let Some((k0, _)) = self.layers.first() else {
            return Ok(Vec::new());
        };
        let (b, nh, t, dh) = k0.dims4()?;
        let d = nh * dh;
        let mut rows: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
        for (li, (k, v)) in self.layers.iter().enumerate() {
            // [B, h, T, dh] -> [B, T, h, dh]: token-major rows.
            let k: Vec<f32> = k.transpose(1, 2)?.flatten_all()?.to_vec1()?;
            let v: Vec<f32> = v.transpose(1, 2)?.flatten_all()?.to_vec1()?;
            for (i, row) in rows.iter_mut().enumerate() {
                for p in 0..t {
                    let at = (i * t + p) * d;
                    row.append(li, &k[at..at + d], &v[at..at + d]);
                }
            }
        }
        for row in &mut rows {
            row.advance(t);
        }
        Ok(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each key lands in its block, dimension-major; a truncated cache equals one that
    /// never held the dropped positions.
    #[test]
    fn keys_sit_in_dimension_major_blocks_and_truncate_cleanly() {
        let d = 3;
        let key = |p: usize| [p as f32, 10.0 + p as f32, 20.0 + p as f32];
        let mut full = RowKv::default();
        let mut short = RowKv::default();
        let n = KEY_BLOCK + 3;
        for p in 0..n {
            full.append(0, &key(p), &key(p));
            if p < 5 {
                short.append(0, &key(p), &key(p));
            }
        }
        full.advance(n);
        short.advance(5);
        let c = full.layer(0, d);
        assert_eq!(c.t, n);
        assert_eq!(c.keys.len(), 2 * d * KEY_BLOCK);
        // Position KEY_BLOCK + 1: block 1, slot 1; dimension 2.
        let p = KEY_BLOCK + 1;
        assert_eq!(c.keys[d * KEY_BLOCK + 2 * KEY_BLOCK + 1], 20.0 + p as f32);
        assert_eq!(c.values[p * d..(p + 1) * d], key(p));
        assert_eq!(full.layers[0].prefix(d, 5).t, 5);
        full.truncate(5);
        assert_eq!(full.len(), 5);
        assert_eq!(full.layer(0, d), short.layer(0, d));
    }
}
