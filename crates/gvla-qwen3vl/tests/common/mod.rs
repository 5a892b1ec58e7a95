//! Shared by the integration tests: the conformance fixture's paths and a tensor comparison.
#![allow(clippy::unwrap_used, dead_code)] // Test helpers: a panic is a test failure.

use candle_core::Tensor;
use std::path::PathBuf;

/// `scripts/qwen3vl/fixture` (written by `scripts/qwen3vl/make_fixture.py`).
pub fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scripts/qwen3vl/fixture")
}

pub fn image(name: &str) -> image::RgbImage {
    image::open(fixture().join(name)).unwrap().to_rgb8()
}

/// Max |a − b| over all elements (shapes must agree).
pub fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar()
        .unwrap()
}
