//! The evaluation report: Table I as Markdown / CSV, `metrics.json`, and the pictures.

use std::fmt::Write as _;
use std::path::Path;

use gvla_governor::MahalanobisStats;
use serde::{Deserialize, Serialize};

use crate::strategy::{LatencyRule, StrategyMetrics};
use crate::{EvalConfig, EvalError, RoutedLatency};

/// One point of the Fig. 2 scatter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScatterPoint {
    pub base_ade: f64,
    pub probability: f64,
    pub long_tail: bool,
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
    pub random_rate: f64,
    /// α of the governor (route where r_φ > α).
    pub governor_threshold: f64,
    pub mahalanobis: MahalanobisStats,
    /// Table I rows: π_b only, π_s only, Random, Mahalanobis, AESOP, Governor, Oracle.
    pub strategies: Vec<StrategyMetrics>,
    pub seconds: f64,
    #[serde(skip)]
    pub scatter: Vec<ScatterPoint>,
}

fn rel(x: f64, base: f64) -> String {
    if base == 0.0 || !x.is_finite() {
        String::new()
    } else {
        format!(" ({:+.1}%)", (x - base) / base * 100.0)
    }
}

fn opt(x: Option<f64>) -> f64 {
    x.unwrap_or(f64::NAN)
}

impl EvalReport {
    fn base(&self) -> Option<&StrategyMetrics> {
        self.strategies.first()
    }

    /// How each strategy's latency is counted, in words (printed with the table).
    pub fn latency_accounting(&self) -> String {
        let routed = match self.config.routed_latency {
            RoutedLatency::PrefillPlusSlow => {
                "base_prefill_ms (the base prefill that produces the embedding; the whole base_latency_ms where that column is absent) + c + slow_latency_ms"
            }
            RoutedLatency::SlowOnly => "c + slow_latency_ms (the slow call reuses the base prefill through the shared context)",
        };
        let costs: Vec<String> = self
            .strategies
            .iter()
            .filter_map(|s| match s.latency_rule {
                LatencyRule::Router { cost_ms, .. } => {
                    Some(format!("{} c = {cost_ms:.4} ms", s.name))
                }
                LatencyRule::Direct => None,
            })
            .collect();
        format!(
            "Latency per decision: π_b only = base_latency_ms; π_s only = slow_latency_ms; Random and Oracle \
             (route known before any model runs) = slow_latency_ms if routed, else base_latency_ms; Mahalanobis, \
             AESOP, Governor (router on every decision, median single-decision cost c measured in this run{}): \
             not routed = base_latency_ms + c, routed = {routed}. Mean ± population std over the test decisions.",
            if costs.is_empty() { String::new() } else { format!(": {}", costs.join(", ")) }
        )
    }

    /// Table I in Markdown, relative change against π_b only in parentheses.
    pub fn table_markdown(&self) -> String {
        let mut s = String::new();
        let b = self.base().cloned();
        let b = b.as_ref();
        let _ = writeln!(
            s,
            "| Routing strategy | ADE mean (m) | ADE median (m) | ADE P90 (m) | ADE_90 mean (m) | ADE_90 median (m) | Latency (ms) | Activation (%) | AUROC | TPR / FPR at α |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for m in &self.strategies {
            let r = |x: f64, f: fn(&StrategyMetrics) -> f64| {
                if m.name == b.map_or("", |b| b.name.as_str()) {
                    String::new()
                } else {
                    rel(x, b.map_or(f64::NAN, f))
                }
            };
            let (auc, op) = match &m.router {
                Some(r) => (
                    format!("{:.3}", r.test_auroc),
                    format!("{:.1}% / {:.1}%", r.test_tpr * 100.0, r.test_fpr * 100.0),
                ),
                None => ("–".into(), "–".into()),
            };
            let _ = writeln!(
                s,
                "| {} | {:.3}{} | {:.3}{} | {:.3}{} | {:.3}{} | {:.3}{} | {:.1} ± {:.1}{} | {:.2} | {auc} | {op} |",
                m.name,
                m.ade_mean,
                r(m.ade_mean, |b| b.ade_mean),
                m.ade_median,
                r(m.ade_median, |b| b.ade_median),
                m.ade_p90,
                r(m.ade_p90, |b| b.ade_p90),
                opt(m.ade90_mean),
                r(opt(m.ade90_mean), |b| opt(b.ade90_mean)),
                opt(m.ade90_median),
                r(opt(m.ade90_median), |b| opt(b.ade90_median)),
                m.latency_mean_ms,
                m.latency_std_ms,
                r(m.latency_mean_ms, |b| b.latency_mean_ms),
                m.activation * 100.0,
            );
        }
        s
    }

    /// The full `table.md`: context, Table I, thresholds and the latency accounting.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Routing evaluation (Table I)\n\n{} training decisions, {} test decisions. ε_90 = {:.4} m (90th percentile of the \
             training base ADE); ADE_90 is over the oracle's activation subset (test base ADE ≥ ε_90, {:.2}% of the test set). \
             Random routes {:.2}% of the decisions (seed {}).\n\n",
            self.n_train,
            self.n_test,
            self.epsilon_90,
            self.oracle_rate * 100.0,
            self.random_rate * 100.0,
            self.config.seed
        );
        s.push_str(&self.table_markdown());
        s.push_str("\nThresholds (route where score > α):\n\n");
        for m in &self.strategies {
            if let Some(r) = &m.router {
                let _ = writeln!(
                    s,
                    "- {} on `{}`: α = {:.6}, calibrated on {} ({:?}): FPR {:.2}%, TPR {:.2}% there.",
                    m.name,
                    r.input,
                    r.threshold,
                    r.calibration.calibration_set,
                    r.calibration.method,
                    r.calibration.achieved.fpr * 100.0,
                    r.calibration.achieved.tpr * 100.0
                );
            }
        }
        let _ = writeln!(
            s,
            "\nMahalanobis: Ledoit–Wolf shrinkage {:.4} (d = {}).",
            self.mahalanobis.shrinkage, self.mahalanobis.d
        );
        let _ = writeln!(s, "\n{}", self.latency_accounting());
        s
    }

    /// Table I as CSV (absolute values; relative changes are derivable).
    pub fn table_csv(&self) -> String {
        let mut s = String::from(
            "strategy,ade_mean,ade_median,ade_p90,ade90_mean,ade90_median,latency_mean_ms,latency_std_ms,activation,auroc,tpr,fpr,threshold,router_cost_ms\n",
        );
        for m in &self.strategies {
            let r = m.router.as_ref();
            let f = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v}"));
            let _ = writeln!(
                s,
                "\"{}\",{},{},{},{},{},{},{},{},{},{},{},{},{}",
                m.name,
                m.ade_mean,
                m.ade_median,
                m.ade_p90,
                f(m.ade90_mean),
                f(m.ade90_median),
                m.latency_mean_ms,
                m.latency_std_ms,
                m.activation,
                f(r.map(|r| r.test_auroc)),
                f(r.map(|r| r.test_tpr)),
                f(r.map(|r| r.test_fpr)),
                f(r.map(|r| r.threshold)),
                f(r.map(|r| r.cost_ms)),
            );
        }
        s
    }

    /// Writes table.md, table.csv, config.json, roc, fig2_scatter and ade_cdf (.svg and .png) and,
    /// last, metrics.json into `dir`; every file atomically.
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
        atomic_write(&dir.join("metrics.json"), &json(self, dir)?)
    }
}

fn json<T: Serialize>(v: &T, dir: &Path) -> Result<Vec<u8>, EvalError> {
    serde_json::to_vec_pretty(v).map_err(|e| EvalError::Io {
        path: dir.to_path_buf(),
        source: std::io::Error::other(e),
    })
}

/// Temp file in the same directory, then rename.
pub(crate) fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let io = |source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(io)?;
    std::io::Write::write_all(&mut tmp, bytes).map_err(io)?;
    // Temp files are created 0600; a report is an ordinary readable file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o644)).map_err(io)?;
    }
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}
