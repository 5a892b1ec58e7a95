//! THE long-tail definition (GovernorVLA eq. 10): ε_90 is the 90th percentile of the base
//! policy's ADE over the training region (numpy's linear interpolation), and a decision is
//! long-tail where its base ADE is ≥ ε_90. Labels, curation, reports and examples all ask
//! this type, so the rule cannot drift between them.

use crate::percentile;
use serde::{Deserialize, Serialize};

/// The percentile that bounds the long tail.
const QUANTILE: f64 = 90.0;

/// The long tail of a training region, fitted once from its base ADEs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LongTail {
    /// ε_90: the 90th percentile (numpy "linear") of the training region's base ADE, metres.
    pub epsilon_90: f64,
}

impl LongTail {
    /// Fits ε_90 on `ades` (the training region's base ADEs); `None` when `ades` is empty or
    /// holds a NaN (there is then no percentile to take).
    pub fn fit(ades: &[f64]) -> Option<Self> {
        percentile(ades, QUANTILE).map(|epsilon_90| Self { epsilon_90 })
    }

    /// A long tail with a known ε_90 (e.g. one saved with a trained governor).
    pub fn new(epsilon_90: f64) -> Self {
        Self { epsilon_90 }
    }

    /// Whether a decision with base ADE `ade` is long-tail: `ade ≥ ε_90`.
    pub fn contains(&self, ade: f64) -> bool {
        ade >= self.epsilon_90
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_is_numpys_p90_and_the_boundary_is_in_the_tail() {
        let ades: Vec<f64> = (1..=10).map(f64::from).collect();
        // numpy.percentile(1..=10, 90) = 9.1
        let t = LongTail::fit(&ades).unwrap();
        assert!((t.epsilon_90 - 9.1).abs() < 1e-12);
        assert!(t.contains(10.0) && !t.contains(9.0));
        assert!(LongTail::new(2.0).contains(2.0));
        assert!(LongTail::fit(&[]).is_none());
        assert!(LongTail::fit(&[1.0, f64::NAN]).is_none());
    }
}
