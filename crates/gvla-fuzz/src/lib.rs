//! The one home of what the property-based fuzz targets of every crate share (a
//! dev-dependency only): how many cases a target runs and how a valid input is damaged.
//!
//! Case counts: each target passes a small CI default (a few seconds in release);
//! `GVLA_FUZZ_CASES=100000` runs every target longer on demand. The seed is fixed (CI
//! runs the same cases every time); `GVLA_FUZZ_SEED=<u64>` explores other ones.

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

/// The runner configuration of a fuzz target whose CI default is `default_cases`.
pub fn config(default_cases: u32) -> Config {
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
    Config {
        cases: env("GVLA_FUZZ_CASES").map_or(default_cases, |n| n as u32),
        rng_seed: RngSeed::Fixed(env("GVLA_FUZZ_SEED").unwrap_or(13)),
        // A failure is kept as an explicit regression test, not a file beside the source.
        failure_persistence: None,
        max_shrink_iters: 2048,
        ..Config::default()
    }
}

/// One damage done to a byte string.
#[derive(Debug, Clone)]
pub enum Mutation {
    /// Flip bit `bit` of the byte at (position mod length).
    FlipBit { at: usize, bit: u8 },
    /// Overwrite the byte at (position mod length).
    Set { at: usize, byte: u8 },
    /// Cut the input at (position mod (length + 1)).
    Truncate { at: usize },
    /// Insert bytes at (position mod (length + 1)).
    Insert { at: usize, bytes: Vec<u8> },
    /// Remove up to `len` bytes from (position mod length).
    Remove { at: usize, len: usize },
}

/// Tokens that often break text parsers, inserted by [`mutation`].
const NASTY: [&[u8]; 14] = [
    b"NaN",
    b"inf",
    b"-inf",
    b"1e309",
    b"-0",
    b"\n",
    b",",
    b"\"",
    b"../",
    b"/etc/passwd",
    b"\xff\xfe",
    b"{",
    b"]",
    b"18446744073709551616",
];

/// A random [`Mutation`].
pub fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(at, bit)| Mutation::FlipBit { at, bit }),
        (any::<usize>(), any::<u8>()).prop_map(|(at, byte)| Mutation::Set { at, byte }),
        any::<usize>().prop_map(|at| Mutation::Truncate { at }),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..8))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        (any::<usize>(), 0..NASTY.len()).prop_map(|(at, k)| Mutation::Insert {
            at,
            bytes: NASTY[k].to_vec()
        }),
        (any::<usize>(), 1usize..64).prop_map(|(at, len)| Mutation::Remove { at, len }),
    ]
}

/// Between 1 and `max` mutations.
pub fn mutations(max: usize) -> impl Strategy<Value = Vec<Mutation>> {
    proptest::collection::vec(mutation(), 1..=max)
}

/// `bytes` with every mutation applied in order.
pub fn apply(bytes: &[u8], muts: &[Mutation]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for m in muts {
        let n = b.len();
        match m {
            Mutation::FlipBit { at, bit } if n > 0 => b[at % n] ^= 1 << bit,
            Mutation::Set { at, byte } if n > 0 => b[at % n] = *byte,
            Mutation::Truncate { at } => b.truncate(at % (n + 1)),
            Mutation::Insert { at, bytes } => {
                let at = at % (n + 1);
                b.splice(at..at, bytes.iter().copied());
            }
            Mutation::Remove { at, len } if n > 0 => {
                let at = at % n;
                b.drain(at..(at + len).min(n));
            }
            _ => {}
        }
    }
    b
}
