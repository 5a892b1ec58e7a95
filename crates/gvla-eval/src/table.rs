//! Table I as Markdown (relative changes against π_b only with their scene-bootstrap 95%
//! intervals) and as CSV (absolute values, relative changes and interval bounds).

use std::fmt::Write as _;

use crate::report::EvalReport;
use crate::strategy::{Interval, StrategyKey, StrategyMetrics};

fn opt(x: Option<f64>) -> f64 {
    x.unwrap_or(f64::NAN)
}

/// " (+5.4%)" or " (+5.4% [+3.1, +7.6])" for a relative change given as a fraction.
fn rel_cell(rel: Option<f64>, ci: Option<Interval>) -> String {
    match (rel, ci) {
        (Some(r), Some([lo, hi])) => format!(
            " ({:+.1}% [{:+.1}, {:+.1}])",
            r * 100.0,
            lo * 100.0,
            hi * 100.0
        ),
        (Some(r), None) => format!(" ({:+.1}%)", r * 100.0),
        _ => String::new(),
    }
}

/// " (+5.4%)": relative change of a column without an interval (`base` = π_b's value).
fn rel_plain(x: f64, base: Option<f64>) -> String {
    match base {
        Some(b) if b != 0.0 && x.is_finite() => format!(" ({:+.1}%)", (x - b) / b * 100.0),
        _ => String::new(),
    }
}

fn gap_cell(m: &StrategyMetrics) -> String {
    match (m.gap_captured, m.gap_captured_ci) {
        (Some(g), Some([lo, hi])) => {
            format!("{:.1}% [{:.1}, {:.1}]", g * 100.0, lo * 100.0, hi * 100.0)
        }
        (Some(g), None) => format!("{:.1}%", g * 100.0),
        _ => "–".into(),
    }
}

fn metric_cell(x: f64, ci: Option<Interval>) -> String {
    match ci {
        Some([lo, hi]) => format!("{x:.3} [{lo:.3}, {hi:.3}]"),
        None => format!("{x:.3}"),
    }
}

/// One Markdown row of Table I.
fn markdown_row(m: &StrategyMetrics, b: Option<&StrategyMetrics>) -> String {
    let is_base = m.key == StrategyKey::BaseOnly;
    let plain = |x: f64, f: fn(&StrategyMetrics) -> f64| {
        if is_base {
            String::new()
        } else {
            rel_plain(x, b.map(f))
        }
    };
    let (rel, rel90) = if is_base {
        (String::new(), String::new())
    } else {
        (
            rel_cell(m.ade_mean_rel, m.ade_mean_rel_ci),
            rel_cell(m.ade90_mean_rel, m.ade90_mean_rel_ci),
        )
    };
    let (auc, ap, op) = match &m.router {
        Some(r) => (
            metric_cell(r.test_auroc, r.test_auroc_ci),
            metric_cell(r.test_auprc, r.test_auprc_ci),
            format!("{:.1}% / {:.1}%", r.test_tpr * 100.0, r.test_fpr * 100.0),
        ),
        None => ("–".into(), "–".into(), "–".into()),
    };
    let tiers = m.tier_shares.map_or(String::new(), |t| {
        format!(
            " (latent {:.1}, textual {:.1})",
            t.latent * 100.0,
            t.textual * 100.0
        )
    });
    format!(
        "| {} | {:.3}{rel} | {:.3}{} | {:.3}{} | {:.3}{rel90} | {:.3}{} | {}{} | {:.2}{tiers} | {} | {auc} | {ap} | {op} |",
        m.name,
        m.ade_mean,
        m.ade_median,
        plain(m.ade_median, |b| b.ade_median),
        m.ade_p90,
        plain(m.ade_p90, |b| b.ade_p90),
        opt(m.ade90_mean),
        opt(m.ade90_median),
        plain(opt(m.ade90_median), |b| opt(b.ade90_median)),
        latency_cell(m.latency_mean_ms, m.latency_std_ms),
        plain(m.latency_mean_ms, |b| b.latency_mean_ms),
        m.activation * 100.0,
        gap_cell(m),
    )
}

/// Mean ± std of a latency with as many decimals as the std needs to show its first
/// significant digit (at least one, at most six): a sub-millisecond spread on a fast
/// model reads "0.31 ± 0.02", not "0.3 ± 0.0".
fn latency_cell(mean: f64, std: f64) -> String {
    let d = if std.is_finite() && std > 0.0 {
        (-std.log10()).ceil().clamp(1.0, 6.0) as usize
    } else {
        1
    };
    format!("{mean:.d$} ± {std:.d$}")
}

impl EvalReport {
    /// Table I in Markdown: relative change against π_b only in parentheses, with the
    /// scene-bootstrap 95% interval (in percentage points of the change) where computed.
    pub fn table_markdown(&self) -> String {
        let b = self
            .strategies
            .iter()
            .find(|m| m.key == StrategyKey::BaseOnly);
        let mut s = String::from(
            "| Routing strategy | ADE mean (m) | ADE median (m) | ADE P90 (m) | ADE_90 mean (m) | ADE_90 median (m) | Latency (ms) | Activation (%) | Oracle gap captured | AUROC | AUPRC | TPR / FPR at α |\n\
             |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for m in &self.strategies {
            s.push_str(&markdown_row(m, b));
            s.push('\n');
        }
        s
    }

    /// Table I as CSV: absolute values, relative changes (fractions), gap captured and the
    /// bootstrap interval bounds (empty where not computed).
    pub fn table_csv(&self) -> String {
        let mut s = String::from(
            "strategy,key,ade_mean,ade_median,ade_p90,ade90_mean,ade90_median,latency_mean_ms,latency_std_ms,activation,\
             ade_mean_rel,ade_mean_rel_lo,ade_mean_rel_hi,ade90_mean_rel,ade90_mean_rel_lo,ade90_mean_rel_hi,\
             gap_captured,gap_captured_lo,gap_captured_hi,auroc,auroc_lo,auroc_hi,auprc,auprc_lo,auprc_hi,tpr,fpr,threshold,router_cost_ms\n",
        );
        let f = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v}"));
        let ci = |c: Option<Interval>| c.map_or(",".to_string(), |[lo, hi]| format!("{lo},{hi}"));
        for m in &self.strategies {
            let r = m.router.as_ref();
            let key = serde_json::to_value(m.key)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default();
            let _ = writeln!(
                s,
                "\"{}\",{key},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                m.name,
                m.ade_mean,
                m.ade_median,
                m.ade_p90,
                f(m.ade90_mean),
                f(m.ade90_median),
                m.latency_mean_ms,
                m.latency_std_ms,
                m.activation,
                f(m.ade_mean_rel),
                ci(m.ade_mean_rel_ci),
                f(m.ade90_mean_rel),
                ci(m.ade90_mean_rel_ci),
                f(m.gap_captured),
                ci(m.gap_captured_ci),
                f(r.map(|r| r.test_auroc)),
                ci(r.and_then(|r| r.test_auroc_ci)),
                f(r.map(|r| r.test_auprc)),
                ci(r.and_then(|r| r.test_auprc_ci)),
                f(r.map(|r| r.test_tpr)),
                f(r.map(|r| r.test_fpr)),
                f(r.map(|r| r.threshold)),
                f(r.map(|r| r.cost_ms)),
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::latency_cell;

    #[test]
    fn a_latency_shows_its_spread() {
        assert_eq!(latency_cell(2.04, 0.31), "2.0 ± 0.3");
        assert_eq!(latency_cell(19.83, 4.8), "19.8 ± 4.8");
        assert_eq!(latency_cell(0.312, 0.021), "0.31 ± 0.02");
        assert_eq!(latency_cell(0.3121, 0.0049), "0.312 ± 0.005");
        assert_eq!(latency_cell(0.05, 0.099), "0.05 ± 0.10");
        // No spread at all (one decision) stays visible as such.
        assert_eq!(latency_cell(1.0, 0.0), "1.0 ± 0.0");
    }
}
