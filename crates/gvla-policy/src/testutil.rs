//! Synthetic decisions for unit tests: whether the lead brakes is visible only in the
//! image (a bright red block), so a policy must read the image to beat constant velocity.

use gvla_data::Decision;

/// The shared synthetic set (`gvla_data::synthetic_decisions`); panics only in tests.
pub fn synthetic(n: usize, seed: u64, side: u32) -> Vec<Decision> {
    gvla_data::synthetic_decisions(n, seed, side).unwrap()
}
