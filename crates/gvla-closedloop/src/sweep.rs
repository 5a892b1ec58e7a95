//! The governor away from its calibrated α: the score-vs-activation curve (the hybrid at a
//! few thresholds, read off the governor's own closed-loop scores), and the latency-scaled
//! governor, whose α is re-picked in closed loop under the run's latency model.
//!
//! Why re-pick: α is calibrated open loop, where thinking is free. In closed loop a slow
//! call leaves the ego on a stale plan for its whole latency, so when slow calls cost
//! seconds a lower activation can score better. The rule (docs/closed-loop.md): among
//! π_b only (α = +∞), the calibrated α and the curve's thresholds, take the α with the
//! highest mean PDMS on *calibration scenes* — scenes `scenes..scenes + calib_scenes` of the
//! same seed, disjoint from the evaluated ones — under the same latency model and scale;
//! ties within [`TIE_PDMS`] go to the lower activation. Only that α is then run on the
//! evaluated scenes, so the reported row is not selected on its own test scenes.

use std::path::Path;
use std::sync::Arc;

use gvla_core::percentile;
use gvla_governor::{Calibration, GovernorError, Router, RouterInput, RouterKind};
use gvla_hybrid::HybridPolicy;
use serde::{Deserialize, Serialize};

use crate::ClosedLoopError;

/// PDMS differences below this count as ties in the latency-scaled pick (lower activation
/// wins): a closer call is noise on a few dozen calibration scenes.
pub const TIE_PDMS: f64 = 0.005;

/// A router that scores as another but routes at its own α.
#[derive(Debug)]
struct AtThreshold {
    inner: Arc<dyn Router>,
    calibration: Calibration,
}

impl Router for AtThreshold {
    fn kind(&self) -> RouterKind {
        self.inner.kind()
    }
    fn name(&self) -> String {
        format!(
            "{} at α = {:.4}",
            self.inner.name(),
            self.calibration.threshold
        )
    }
    fn input(&self) -> RouterInput {
        self.inner.input()
    }
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        self.inner.score(x)
    }
    fn score_each(&self, xs: &[&[f32]]) -> Vec<Result<f64, GovernorError>> {
        self.inner.score_each(xs)
    }
    fn score_batch(&self, xs: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        self.inner.score_batch(xs)
    }
    fn calibration(&self) -> &Calibration {
        &self.calibration
    }
    fn set_calibration(&mut self, calibration: Calibration) {
        self.calibration = calibration;
    }
    fn save(&self, _dir: &Path) -> Result<(), GovernorError> {
        // A sweep point is a view of the saved router, never an artifact of its own.
        Err(GovernorError::Config {
            field: "save",
            problem: "a closed-loop sweep router is not saved".into(),
        })
    }
}

/// The same hybrid (base, reasoner, settings) routing at `alpha`.
pub fn with_threshold(h: &HybridPolicy, alpha: f64) -> Result<HybridPolicy, ClosedLoopError> {
    let router = AtThreshold {
        inner: h.router().clone(),
        calibration: Calibration::manual(alpha, "closed-loop sweep"),
    };
    let mut b =
        HybridPolicy::builder(h.base().clone(), Arc::new(router)).config(h.config().clone());
    if let Some(r) = h.reasoner() {
        b = b.reasoner(r.clone());
    }
    Ok(b.build()?)
}

/// The α that routes about `rate` of decisions scoring `scores` (its (1 − rate) quantile).
pub fn threshold_for_rate(scores: &[f64], rate: f64) -> Option<f64> {
    percentile(scores, 100.0 * (1.0 - rate.clamp(0.0, 1.0)))
}

/// One threshold the latency-scaled pick considered.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// α (`None`: +∞, π_b only).
    pub threshold: Option<f64>,
    pub calib_pdms: f64,
    pub calib_activation: f64,
}

/// The latency-scaled governor's choice and what it was chosen from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScaledPick {
    pub calib_scenes: usize,
    /// First calibration scene (the evaluated scenes are `0..calib_first`).
    pub calib_first: usize,
    pub candidates: Vec<Candidate>,
    /// Index into `candidates`.
    pub chosen: usize,
}

impl ScaledPick {
    /// The rule of the module docs over `candidates` (non-empty).
    pub fn pick(calib_first: usize, calib_scenes: usize, candidates: Vec<Candidate>) -> Self {
        let best = candidates
            .iter()
            .map(|c| c.calib_pdms)
            .fold(f64::NEG_INFINITY, f64::max);
        let chosen = (0..candidates.len())
            .filter(|&i| candidates[i].calib_pdms + TIE_PDMS >= best)
            .min_by(|&a, &b| {
                candidates[a]
                    .calib_activation
                    .total_cmp(&candidates[b].calib_activation)
            })
            .unwrap_or(0);
        Self {
            calib_scenes,
            calib_first,
            candidates,
            chosen,
        }
    }

    pub fn threshold(&self) -> Option<f64> {
        self.candidates.get(self.chosen).and_then(|c| c.threshold)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(threshold: Option<f64>, calib_pdms: f64, calib_activation: f64) -> Candidate {
        Candidate {
            threshold,
            calib_pdms,
            calib_activation,
        }
    }

    #[test]
    fn the_pick_takes_the_best_pdms_and_breaks_ties_towards_less_thinking() {
        let p = ScaledPick::pick(10, 5, vec![c(None, 0.50, 0.0), c(Some(0.3), 0.60, 0.4)]);
        assert_eq!(p.threshold(), Some(0.3));
        let p = ScaledPick::pick(10, 5, vec![c(Some(0.3), 0.602, 0.4), c(None, 0.60, 0.0)]);
        assert_eq!(p.threshold(), None);
    }

    #[test]
    fn rate_thresholds_are_score_quantiles() {
        let s: Vec<f64> = (0..=100).map(|i| i as f64 / 100.0).collect();
        let a = threshold_for_rate(&s, 0.1).unwrap_or(f64::NAN);
        assert!((a - 0.9).abs() < 1e-9, "{a}");
    }
}
