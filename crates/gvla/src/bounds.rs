//! Documented bounds of the CLI's size flags, checked by clap at parse time: an absurd
//! `--hidden 1e12` is a usage error naming the flag and its range, not an allocation
//! abort minutes later. The governor bounds are the library's own (`gvla_governor`).

use clap::builder::RangedU64ValueParser;

/// Most decisions a synthetic table pair may hold (`--synthetic`, `--n-train`, `--n-test`):
/// at the largest embedding dimension that is ~4 GiB of embeddings per million rows.
pub const MAX_SYNTHETIC_ROWS: usize = 2_000_000;
/// Most timed calls of a benchmark.
pub const MAX_ITERS: usize = 10_000_000;

/// A `usize` flag in `lo..=hi`.
pub fn size(lo: usize, hi: usize) -> RangedU64ValueParser<usize> {
    RangedU64ValueParser::<usize>::new().range(lo as u64..=hi as u64)
}

/// Hidden width of a governor: `1..=gvla_governor::MAX_HIDDEN`.
pub fn hidden() -> RangedU64ValueParser<usize> {
    size(1, gvla_governor::MAX_HIDDEN)
}

/// Networks in a governor's ensemble: `1..=gvla_governor::MAX_MEMBERS`.
pub fn members() -> RangedU64ValueParser<usize> {
    size(1, gvla_governor::MAX_MEMBERS)
}

/// Embedding dimension of a synthetic or untrained governor: `1..=MAX_EMBEDDING_DIM`.
pub fn dim() -> RangedU64ValueParser<usize> {
    size(1, gvla_governor::MAX_EMBEDDING_DIM)
}

/// Rows of a synthetic table: `0..=MAX_SYNTHETIC_ROWS`.
pub fn rows() -> RangedU64ValueParser<usize> {
    size(0, MAX_SYNTHETIC_ROWS)
}
