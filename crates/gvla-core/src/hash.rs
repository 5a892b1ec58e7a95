//! The one stable hash of the workspace: FNV-1a 64. Scene splits and demo stage
//! fingerprints must be reproducible across Rust versions, platforms and runs, which rules
//! out `std`'s `DefaultHasher` (its algorithm is unspecified and may change).

/// FNV-1a 64 offset basis.
const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64 prime.
const PRIME: u64 = 0x0100_0000_01b3;

/// FNV-1a 64 of `bytes`, its offset basis XOR-ed with `seed` (seed 0 is plain FNV-1a), so
/// one function serves both unseeded fingerprints and seeded scene splits.
pub fn fnv1a64(bytes: &[u8], seed: u64) -> u64 {
    bytes.iter().fold(OFFSET ^ seed, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(PRIME)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_published_fnv1a_vectors_and_seeds_the_basis() {
        // Reference values of FNV-1a 64 (Fowler/Noll/Vo test suite).
        assert_eq!(fnv1a64(b"", 0), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a", 0), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar", 0), 0x8594_4171_f739_67e8);
        // A seed only changes the starting state.
        let seeded = b"us-000001"
            .iter()
            .fold(OFFSET ^ 7, |h, &b| (h ^ u64::from(b)).wrapping_mul(PRIME));
        assert_eq!(fnv1a64(b"us-000001", 7), seeded);
        assert_ne!(fnv1a64(b"us-000001", 7), fnv1a64(b"us-000001", 0));
    }
}
