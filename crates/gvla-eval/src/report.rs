//! The evaluation report: Table I as Markdown / CSV, `metrics.json`, and the pictures.

use std::fmt::Write as _;
use std::path::Path;

use std::collections::HashSet;

use gvla_data::ScoredDecision;
use gvla_governor::{CalibrationMethod, MahalanobisStats, TierMethod};
use serde::{Deserialize, Serialize};

use crate::bootstrap::BootstrapInfo;
use crate::strategy::{LatencyRule, StrategyMetrics};
use crate::{EvalConfig, EvalError, RoutedLatency};

/// The three-tier thresholds `EvalReport::write` saves (a `gvla_governor::TierCalibration`).
pub const TIERS_FILE: &str = "tiers.json";

/// One point of the Fig. 2 scatter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScatterPoint {
    pub base_ade: f64,
    pub probability: f64,
    pub long_tail: bool,
}

/// Size of a table: decisions and distinct scenes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TableSize {
    pub decisions: usize,
    pub scenes: usize,
}

impl TableSize {
    pub fn of(rows: &[ScoredDecision]) -> Self {
        let scenes: HashSet<&str> = rows.iter().map(|r| r.scene_id.as_str()).collect();
        Self {
            decisions: rows.len(),
            scenes: scenes.len(),
        }
    }
}

/// Everything one `evaluate` run measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub config: EvalConfig,
    pub n_train: usize,
    pub n_test: usize,
    /// ε_90 of the training region (eq. 10), metres.
    pub epsilon_90: f64,
    /// Fraction of test decisions with base ADE ≥ ε_90.
    pub oracle_rate: f64,
    /// Test decisions with base ADE ≥ ε_90 (the long tail under the `us` ε_90) and their
    /// share of the test set (= `oracle_rate`).
    pub n_long_tail: usize,
    pub long_tail_share: f64,
    pub random_rate: f64,
    /// α of the first governor row (route where r_φ > α); the line in Fig. 2.
    pub governor_threshold: f64,
    /// Share of the test rows where the slow policy ran whose output parsed (`slow_parsed`);
    /// `None` where the table has no such flag.
    pub slow_parse_rate: Option<f64>,
    /// Share of the test rows whose fast output parsed (`base_parsed`; the rest carry the
    /// constant-velocity fallback); `None` where the table has no such flag.
    #[serde(default)]
    pub fast_parse_rate: Option<f64>,
    /// The calibration tables the governor rows used (`None`: not given).
    pub us_val: Option<TableSize>,
    pub de_cal: Option<TableSize>,
    pub test_scenes: usize,
    /// How the 95% intervals were computed.
    pub bootstrap: BootstrapInfo,
    /// What the Mahalanobis fit found (`None` where that row was not evaluated).
    pub mahalanobis: Option<MahalanobisStats>,
    /// Table I rows: π_b only, π_s only, Random, Mahalanobis, AESOP, the governor rows, Oracle.
    pub strategies: Vec<StrategyMetrics>,
    pub seconds: f64,
    #[serde(skip)]
    pub scatter: Vec<ScatterPoint>,
}

fn method(m: &CalibrationMethod) -> String {
    match *m {
        CalibrationMethod::Fpr { target_fpr } => format!("target FPR {:.1}%", target_fpr * 100.0),
        CalibrationMethod::Rate { target_rate } => {
            format!("target activation {:.1}%", target_rate * 100.0)
        }
        CalibrationMethod::Conformal { delta } => format!("split-conformal δ = {delta}"),
        CalibrationMethod::Budget {
            max_latency_ms,
            mean_latency_ms,
            mean_ade,
        } => format!(
            "lowest mean ADE with mean latency ≤ {max_latency_ms:.2} ms (achieved {mean_latency_ms:.2} ms, ADE {mean_ade:.3} m)"
        ),
        CalibrationMethod::Manual => "set by hand".into(),
    }
}

impl EvalReport {
    /// How each strategy's latency is counted, in words (printed with the table).
    pub fn latency_accounting(&self) -> String {
        let routed = match self.config.routed_latency {
            RoutedLatency::PrefillPlusSlow => {
                "base_prefill_ms (the base prefill that produces the embedding; the whole base_latency_ms where that column is absent) + c + slow_latency_ms"
            }
            RoutedLatency::SlowOnly => "c + slow_latency_ms (the slow call reuses the base prefill through the shared context)",
        };
        let mut costs: Vec<String> = Vec::new();
        for s in &self.strategies {
            if let LatencyRule::Router { cost_ms, .. } = s.latency_rule {
                let c = format!("c = {cost_ms:.4} ms");
                let who = if s.key.is_governor() {
                    "Governor"
                } else {
                    s.name.as_str()
                };
                let entry = format!("{who} {c}");
                if !costs.contains(&entry) {
                    costs.push(entry);
                }
            }
        }
        format!(
            "Latency per decision: π_b only = base_latency_ms; π_s only = slow_latency_ms; Random and Oracle \
             (route known before any model runs) = slow_latency_ms if routed, else base_latency_ms; Mahalanobis, \
             AESOP, Governor rows (router on every decision, median single-decision cost c measured in this run{}): \
             not routed = base_latency_ms + c, routed = {routed}.{} Mean ± population std over the test decisions.",
            if costs.is_empty() { String::new() } else { format!(": {}", costs.join(", ")) },
            if self.strategies.iter().any(|s| s.tier_shares.is_some()) {
                " π_z only = latent_latency_ms; a three-tier decision on the latent tier is counted like a routed one with latent_latency_ms in place of slow_latency_ms."
            } else {
                ""
            }
        )
    }

    /// Loud warnings about the evaluation's validity (empty when there are none).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if let Some(r) = self
            .slow_parse_rate
            .filter(|&r| r < self.config.min_slow_parse_rate)
        {
            w.push(format!(
                "WARNING: only {:.1}% of the slow policy's outputs parsed on the test set (< {:.0}%). \
                 A decision whose slow output does not parse falls back to the base plan, so the π_s rows \
                 (π_s only and every routed decision) then mostly measure that fallback, not the reasoner.",
                r * 100.0,
                self.config.min_slow_parse_rate * 100.0
            ));
        }
        if let Some(r) = self
            .fast_parse_rate
            .filter(|&r| r < self.config.min_slow_parse_rate)
        {
            w.push(format!(
                "WARNING: only {:.1}% of the base policy's fast outputs parsed on the test set (< {:.0}%). \
                 A fast output that does not parse takes the constant-velocity plan of the history, so \
                 π_b's ADE (and every label and fallback built on it) then mostly measures that extrapolation.",
                r * 100.0,
                self.config.min_slow_parse_rate * 100.0
            ));
        }
        w
    }

    /// Context of Table I in Markdown: ε_90 and the long-tail share, the slow parse rate
    /// (with its warning), the bootstrap, the calibration tables and every router's α.
    pub fn notes_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "- ε_90 = {:.4} m (90th percentile of the `us` training base ADE; the one long-tail definition: base ADE ≥ ε_90). \
             Test long-tail share: {} of {} decisions = {:.2}% (the oracle's activation; ADE_90 is over this subset).",
            self.epsilon_90, self.n_long_tail, self.n_test, self.long_tail_share * 100.0
        );
        let _ = match self.slow_parse_rate {
            Some(r) => writeln!(s, "- Slow outputs that parsed on the test set: {:.1}% (the rest fell back to the base plan).", r * 100.0),
            None => writeln!(s, "- Slow parse rate: unknown (the test table has no `slow_parsed` column)."),
        };
        if let Some(r) = self.fast_parse_rate {
            let _ = writeln!(s, "- Fast outputs that parsed on the test set: {:.1}% (the rest took the constant-velocity plan).", r * 100.0);
        }
        for w in self.warnings() {
            let _ = writeln!(s, "\n**{w}**\n");
        }
        let b = &self.bootstrap;
        if b.resamples > 0 {
            let _ = writeln!(
                s,
                "- [lo, hi]: 95% percentile intervals (2.5th/97.5th) of a {}-level bootstrap, {} resamples of the {} test {}s (seed {}); \
                 for ADE the interval is of the relative change against π_b only, in percentage points.",
                b.unit, b.resamples, b.scenes, b.unit, b.seed
            );
        }
        let _ = writeln!(
            s,
            "- Oracle gap captured = (ADE_πb − ADE) / (ADE_πb − ADE_oracle) on the population mean ADE (0% = π_b only, 100% = oracle)."
        );
        let size = |t: &Option<TableSize>| {
            t.map_or("not given".to_string(), |t| {
                format!("{} decisions, {} scenes", t.decisions, t.scenes)
            })
        };
        let _ = writeln!(
            s,
            "- Governor calibration tables: `us` validation scenes: {}; `de` calibration split: {} (scene-disjoint from the {} test scenes).",
            size(&self.us_val), size(&self.de_cal), self.test_scenes
        );
        s.push_str(&self.tier_notes());
        s.push_str("\nThresholds (route where score > α):\n\n");
        for m in &self.strategies {
            if let Some(r) = &m.router {
                let c = &r.calibration;
                let _ = writeln!(
                    s,
                    "- {} on `{}`: α = {:.6}, {} on {}: there FPR {:.2}%, TPR {:.2}%, activation {:.2}%{}.",
                    m.name, r.input, r.threshold, method(&c.method), c.calibration_set,
                    c.achieved.fpr * 100.0, c.achieved.tpr * 100.0, c.achieved.activation * 100.0,
                    c.fpr_bound.map(|b| format!(" (conformal FPR bound {b:.4})")).unwrap_or_default()
                );
            }
        }
        s
    }

    /// The three-tier row's thresholds, how they were calibrated, and its latency against
    /// the two-tier governor's on the test set (empty without that row).
    fn tier_notes(&self) -> String {
        let Some((m, c)) = self
            .strategies
            .iter()
            .find_map(|m| m.tier_calibration.as_ref().map(|c| (m, c)))
        else {
            return String::new();
        };
        let two = self.strategies.iter().find(|r| r.key.is_governor());
        let vs = two.map_or(String::new(), |t| {
            format!(
                "; on the test set {:.2} ms against the two-tier row's {:.2} ms (population ADE {:.3} vs {:.3} m)",
                m.latency_mean_ms, t.latency_mean_ms, m.ade_mean, t.ade_mean
            )
        });
        let sh = m.tier_shares.unwrap_or_default();
        format!(
            "- {}: fast where s ≤ α_z = {:.6}, latent where α_z < s ≤ α_s = {:.6}, textual above; \
             calibrated on {} to the lowest mean ADE within {}: there {:.2} ms, ADE {:.3} m, shares \
             fast/latent/textual {:.1}/{:.1}/{:.1}%; test shares {:.1}/{:.1}/{:.1}%{vs}.\n",
            m.name,
            c.thresholds.latent,
            c.thresholds.textual,
            c.calibration_set,
            match c.method {
                TierMethod::Budget { max_latency_ms } => format!("{max_latency_ms:.2} ms mean latency"),
                TierMethod::Rates { latent_rate, textual_rate } => {
                    format!("target rates latent {latent_rate}, textual {textual_rate}")
                }
                TierMethod::Manual => "manual thresholds".into(),
            },
            c.mean_latency_ms,
            c.mean_ade,
            c.shares.fast * 100.0,
            c.shares.latent * 100.0,
            c.shares.textual * 100.0,
            sh.fast * 100.0,
            sh.latent * 100.0,
            sh.textual * 100.0,
        )
    }

    /// The full `table.md`: context, Table I, notes, thresholds and the latency accounting.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Routing evaluation (Table I)\n\n{} training decisions, {} test decisions ({} scenes). \
             Random routes {:.2}% of the decisions (seed {}).\n\n",
            self.n_train,
            self.n_test,
            self.test_scenes,
            self.random_rate * 100.0,
            self.config.seed
        );
        s.push_str(&self.table_markdown());
        s.push('\n');
        s.push_str(&self.notes_markdown());
        if let Some(m) = &self.mahalanobis {
            let _ = writeln!(
                s,
                "\nMahalanobis: Ledoit–Wolf shrinkage {:.4} (d = {}).",
                m.shrinkage, m.d
            );
        }
        let _ = writeln!(s, "\n{}", self.latency_accounting());
        s
    }

    /// Writes table.md, table.csv, config.json, roc, fig2_scatter and ade_cdf (.svg and .png),
    /// `tiers.json` (the three-tier row's thresholds, which `gvla serve --tiers` reads) where
    /// that row exists and, last, metrics.json into `dir`; every file atomically.
    pub fn write(&self, dir: &Path) -> Result<(), EvalError> {
        let io = |source| EvalError::Io {
            path: dir.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        atomic_write(&dir.join("table.md"), self.markdown().as_bytes())?;
        atomic_write(&dir.join("table.csv"), self.table_csv().as_bytes())?;
        atomic_write(&dir.join("config.json"), &json(&self.config, dir)?)?;
        crate::plots::write_all(self, dir)?;
        if let Some(c) = self
            .strategies
            .iter()
            .find_map(|m| m.tier_calibration.as_ref())
        {
            atomic_write(&dir.join(TIERS_FILE), &json(c, dir)?)?;
        }
        atomic_write(&dir.join("metrics.json"), &json(self, dir)?)
    }
}

fn json<T: Serialize>(v: &T, dir: &Path) -> Result<Vec<u8>, EvalError> {
    serde_json::to_vec_pretty(v).map_err(|e| EvalError::Io {
        path: dir.to_path_buf(),
        source: std::io::Error::other(e),
    })
}

/// Writes through the one atomic-write rule (`gvla_data::write_atomic`), errors naming the file.
pub(crate) fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    gvla_data::write_atomic(path, bytes).map_err(|e| EvalError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    })
}
