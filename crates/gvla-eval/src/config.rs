//! Evaluation settings (`EvalConfig`, saved as `config.json`) and the routed-latency rule.

use serde::{Deserialize, Serialize};

/// What a decision routed by a score-based router costs (see `docs/governor.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoutedLatency {
    /// base prefill (needed for the embedding; `base_prefill_ms`, or the whole
    /// `base_latency_ms` where the column is absent) + router + `slow_latency_ms`.
    PrefillPlusSlow,
    /// router + `slow_latency_ms`: the slow call reuses the base prefill (shared context,
    /// prefix cache), so the prefill is not paid twice.
    SlowOnly,
}

/// Evaluation settings; saved as `config.json` beside the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// FPR on the training region the anomaly detectors are calibrated to (§V-A: 5%).
    pub target_fpr: f64,
    /// Activation rate of the random router; `None`: the oracle's rate (§V-A).
    pub random_rate: Option<f64>,
    /// Seed of the random router and of the AESOP bank subsample.
    pub seed: u64,
    /// AESOP: number of nearest nominal neighbours averaged.
    pub aesop_k: usize,
    /// AESOP: at most this many nominal training embeddings in the memory bank (seeded
    /// subsample beyond it; exact kNN costs n_queries × bank × d).
    pub aesop_bank_size: usize,
    pub routed_latency: RoutedLatency,
    /// Measure each router's per-decision cost (median of single-decision calls) and add it
    /// to every decision of that strategy; off: 0 ms (deterministic reports).
    pub measure_router_cost: bool,
    pub router_cost_samples: usize,
    /// Points kept per ROC curve in metrics.json and the plot.
    pub roc_points: usize,
    /// Points drawn in the Fig. 2 scatter (seeded subsample beyond it).
    pub scatter_points: usize,
    /// Scene-level bootstrap resamples of the test set for the 95% intervals (0: none).
    pub bootstrap: usize,
    /// Governor mode (b): the activation rate α is set for on the unlabelled `de`
    /// calibration scores.
    pub target_rate: f64,
    /// Governor mode (d): the mean latency may be at most (1 + this) × the π_b-only mean
    /// latency on the calibration split (1.0: up to twice the fast-only latency).
    pub latency_budget_rel: f64,
    /// Below this share of parsed slow outputs on the test set the report warns that the
    /// π_s rows mostly measure the fallback to the base plan (and, for the fast outputs,
    /// that π_b's rows measure the constant-velocity fallback).
    pub min_slow_parse_rate: f64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            target_fpr: 0.05,
            random_rate: None,
            seed: 0,
            aesop_k: 5,
            aesop_bank_size: 10_000,
            routed_latency: RoutedLatency::PrefillPlusSlow,
            measure_router_cost: true,
            router_cost_samples: 200,
            roc_points: 400,
            scatter_points: 20_000,
            bootstrap: 1000,
            target_rate: 0.14,
            latency_budget_rel: 1.0,
            min_slow_parse_rate: 0.9,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `config.json` as the demo wrote it (runs/full-s1/eval/config.json).
    const SAVED: &str = r#"{
  "target_fpr": 0.05, "random_rate": null, "seed": 1, "aesop_k": 5,
  "aesop_bank_size": 10000, "routed_latency": "prefill_plus_slow",
  "measure_router_cost": true, "router_cost_samples": 200, "roc_points": 400,
  "scatter_points": 20000, "bootstrap": 1000, "target_rate": 0.14,
  "latency_budget_rel": 1.0, "min_slow_parse_rate": 0.9
}"#;

    #[test]
    fn saved_configs_load_and_unknown_fields_are_refused() {
        let c: EvalConfig = serde_json::from_str(SAVED).unwrap();
        assert_eq!(c.seed, 1);
        let partial: EvalConfig = serde_json::from_str(r#"{"seed": 3}"#).unwrap();
        assert_eq!(partial.aesop_k, EvalConfig::default().aesop_k);
        let e = serde_json::from_str::<EvalConfig>(r#"{"sede": 3}"#).unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
    }
}
