//! Planning and history horizons (t_s, H, T_hist, stride) and the H_past they imply.

use crate::CoreError;
use serde::{Deserialize, Serialize};

/// Planning and history horizons (GovernorVLA §III). Defaults are the paper's:
/// t_s = 0.25 s, H = 24 (6 s), T_hist = 2 s so H_past = ⌊T_hist/t_s⌋ + 1 = 9,
/// and a decision every `stride_s` = 1 s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Horizons {
    /// Sampling period t_s of waypoints, seconds.
    pub dt_s: f64,
    /// Number of future waypoints H.
    pub future_steps: usize,
    /// History duration T_hist, seconds.
    pub history_s: f64,
    /// Time between two decisions of one scene, seconds.
    pub stride_s: f64,
}

impl Default for Horizons {
    fn default() -> Self {
        Self {
            dt_s: 0.25,
            future_steps: 24,
            history_s: 2.0,
            stride_s: 1.0,
        }
    }
}

impl Horizons {
    /// H_past = ⌊T_hist / t_s⌋ + 1 (eq. 3).
    pub fn past_steps(&self) -> usize {
        // A small epsilon so that 2.0 / 0.25 lands on 8, not 7.999….
        (self.history_s / self.dt_s + 1e-9).floor() as usize + 1
    }

    /// T_h = H · t_s.
    pub fn future_s(&self) -> f64 {
        self.future_steps as f64 * self.dt_s
    }

    /// Checks the invariants once, at the boundary where a config is read.
    pub fn validate(&self) -> Result<(), CoreError> {
        if !(self.dt_s.is_finite() && self.dt_s > 0.0) {
            return Err(CoreError::Horizons(format!(
                "dt_s must be > 0, got {}",
                self.dt_s
            )));
        }
        if self.future_steps == 0 {
            return Err(CoreError::Horizons("future_steps must be >= 1".into()));
        }
        if !(self.history_s.is_finite() && self.history_s >= 0.0) {
            return Err(CoreError::Horizons(format!(
                "history_s must be >= 0, got {}",
                self.history_s
            )));
        }
        if !(self.stride_s.is_finite() && self.stride_s > 0.0) {
            return Err(CoreError::Horizons(format!(
                "stride_s must be > 0, got {}",
                self.stride_s
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_defaults() {
        let h = Horizons::default();
        assert_eq!(h.past_steps(), 9);
        assert_eq!(h.future_steps, 24);
        assert!((h.future_s() - 6.0).abs() < 1e-12);
        h.validate().unwrap();
    }

    #[test]
    fn missing_fields_default_and_unknown_fields_are_refused() {
        let h: Horizons = serde_json::from_str(r#"{"future_steps": 12}"#).unwrap();
        assert_eq!(h.future_steps, 12);
        assert_eq!(h.past_steps(), 9);
        let e = serde_json::from_str::<Horizons>(r#"{"future_step": 12}"#).unwrap_err();
        assert!(e.to_string().contains("future_step"), "{e}");
    }
}
