//! `report.md` and `metrics.json` of a demo run: Table I, the governor's AUROC and operating
//! point, the per-region policy summary, the plots and the example decisions.

use super::examples::Example;
use super::pipeline::Curation;
use super::preset::DemoConfig;
use super::stages::StageLog;
use super::summary::{RegionSummary, SubsetStats};
use anyhow::Result;
use gvla_data::write_atomic;
use gvla_eval::EvalReport;
use gvla_governor::{Calibration, TrainReport as GovernorReport};
use gvla_policy::{LatentScoreSummary, LatentTrainReport, LongTailReport, TrainReport};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;

/// What the report needs of an evaluation. The full `EvalReport` is kept as JSON, where a
/// NaN (e.g. a TPR without positives) is `null`, so the cached stage record always reads back.
#[derive(Serialize, Deserialize)]
pub struct EvalSummary {
    pub n_test: usize,
    pub epsilon_90: f64,
    pub table_markdown: String,
    pub latency_accounting: String,
    /// ε_90 and the test long-tail share, slow parse rate, bootstrap, calibration tables, α.
    #[serde(default)]
    pub notes_markdown: String,
    /// Loud warnings (e.g. a low slow parse rate); also inside `notes_markdown`.
    #[serde(default)]
    pub warnings: Vec<String>,
    pub report: serde_json::Value,
}

impl EvalSummary {
    pub fn of(r: &EvalReport) -> Result<Self> {
        Ok(Self {
            n_test: r.n_test,
            epsilon_90: r.epsilon_90,
            table_markdown: r.table_markdown(),
            latency_accounting: r.latency_accounting(),
            notes_markdown: r.notes_markdown(),
            warnings: r.warnings(),
            report: serde_json::to_value(r)?,
        })
    }
}

#[derive(Serialize)]
pub struct Report<'a> {
    pub config: &'a DemoConfig,
    pub eval: &'a serde_json::Value,
    pub regions: &'a [RegionSummary],
    pub base: &'a TrainReport,
    pub reasoner: &'a (TrainReport, LongTailReport),
    /// The latent student's training and its scoring of `us_val` and `de` (absent: no tier).
    pub latent: Option<&'a LatentTrainReport>,
    pub latent_scores: &'a [LatentScoreSummary],
    pub governor: &'a GovernorReport,
    /// (FPR calibration used for routing, split-conformal variant for reference).
    pub calibration: &'a (Calibration, Calibration),
    pub examples: &'a [Example],
    pub curation: &'a Curation,
    /// Stages before the report (seconds as they ran; `cached` where this run reused them).
    pub stages: &'a [StageLog],
    #[serde(skip)]
    pub eval_summary: &'a EvalSummary,
}

fn subset_rows(out: &mut String, name: &str, s: &SubsetStats) {
    for (label, a) in [
        ("π_b (fast)", &s.base),
        ("π_s (slow)", &s.slow),
        ("constant velocity", &s.constant_velocity),
        ("mean training trajectory", &s.mean_trajectory),
    ] {
        let _ = writeln!(
            out,
            "| {name} | {label} | {} | {:.3} | {:.3} |",
            a.n, a.mean, a.median
        );
    }
}

impl Report<'_> {
    /// What the terminal shows at the end of the run.
    pub fn terminal(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "\nTable I — routing strategies on the `de` test split (n = {}; the other {:.0}% of the `de` scenes are the governor's `de` calibration split; region shift {:.2}, docs/data.md)\n",
            self.eval_summary.n_test,
            self.config.de_calibration_fraction * 100.0,
            self.config.sim.region_shift
        );
        s.push_str(&self.eval_summary.table_markdown);
        s.push('\n');
        s.push_str(&self.eval_summary.notes_markdown);
        let (c, _) = self.calibration;
        let _ = writeln!(
            s,
            "\nα stored in the governor: {:.4}, calibrated to FPR {:.1}% on {} (achieved TPR {:.1}%, FPR {:.1}%)",
            c.threshold, self.config.target_fpr * 100.0, c.calibration_set,
            c.achieved.tpr * 100.0, c.achieved.fpr * 100.0
        );
        s
    }

    fn markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# GovernorVLA demo report (preset `{}`, seed {})\n",
            self.config.preset, self.config.seed
        );
        s.push_str(&self.terminal());
        let _ = writeln!(
            s,
            "\n## How latency is counted\n\n{}\n",
            self.eval_summary.latency_accounting
        );
        let _ = writeln!(s, "## Pictures\n\n![ROC](eval/roc.svg)\n\n![Fig. 2](eval/fig2_scatter.svg)\n\n![ADE CDF](eval/ade_cdf.svg)\n");
        let _ = writeln!(
            s,
            "## Policies per region\n\nLong tail = base ADE ≥ ε_90 of the `us` training scenes ({:.3} m, as in Table I). \
             `de_test` is the split Table I is evaluated on.\n",
            self.eval_summary.epsilon_90
        );
        let _ = writeln!(s, "| region / subset | policy | n | mean ADE (m) | median ADE (m) |\n|---|---|---|---|---|");
        for r in self.regions {
            subset_rows(&mut s, &format!("{} all", r.region), &r.population);
            subset_rows(&mut s, &format!("{} long tail", r.region), &r.long_tail);
        }
        let parsed: Vec<String> = self
            .regions
            .iter()
            .map(|r| match r.slow_parse_rate {
                Some(p) => format!("{} {:.1}%", r.region, p * 100.0),
                None => format!("{} unknown", r.region),
            })
            .collect();
        let _ = writeln!(s, "\nSlow outputs that parsed: {}.", parsed.join(", "));
        let _ = writeln!(
            s,
            "\n## Training\n\n- π_b: {} parameters, {} training decisions, {:.0} s, final `us` validation ADE {:.3} m (constant velocity {:.3} m; codebook alone {:.3} m).\n- π_s: post-trained from π_b, {:.0} s; data mix: {}.\n- Curation: {} of {} `us` training decisions at or above ε_90 labelled with a chain of thought (`curated/long_tail.jsonl`).\n- Governor: {} rows of {} scenes (the training scenes with their {} errors, then {} fresh `us` scenes), {}, {:.1} s.\n",
            self.base.params, self.base.train_decisions, self.base.total_s, self.base.final_val_ade,
            self.base.val_cv_ade, self.base.codebook_ade, self.reasoner.0.total_s,
            self.reasoner.0.mix.as_deref().unwrap_or("see demo_config.json"),
            self.curation.long_tail, self.curation.population,
            self.governor.n_train + self.governor.n_val,
            self.governor.train_scenes + self.governor.val_scenes,
            if self.config.cross_fits() { "out-of-fold" } else { "in-sample" },
            self.config.governor_scenes,
            self.governor.summary(), self.governor.seconds,
        );
        let _ = writeln!(
            s,
            "## Stages\n\n| stage | seconds | this run |\n|---|---|---|"
        );
        for st in self.stages {
            let how = match (st.cached, st.other_build) {
                (false, _) => "ran",
                (true, false) => "cached",
                (true, true) => "cached, another build",
            };
            let _ = writeln!(s, "| {} | {:.1} | {how} |", st.stage, st.seconds);
        }
        let _ = writeln!(s, "\n## Example decisions (`de`)\n");
        for e in self.examples {
            let _ = writeln!(
                s,
                "### {} — {}\n\nevent `{}`, governor r = {:.3} ({}), ADE fast {:.2} m, slow {}\n\n![{}]({})\n\n> {}\n",
                e.decision_id, e.kind, e.event, e.governor_score,
                if e.routed { "routed slow" } else { "kept fast" }, e.base_ade,
                e.slow_ade.map(|a| format!("{a:.2} m")).unwrap_or_else(|| "—".into()),
                e.decision_id, e.image, e.reasoning.as_deref().unwrap_or("(no reasoning)"),
            );
            if let Some(t) = &e.latent_reasoning {
                let _ = writeln!(
                    s,
                    "Latent student π_z (ADE {}), its M latents verbalised by V_ψ — beside π_s's chain of thought above:\n\n> {t}\n",
                    e.latent_ade.map(|a| format!("{a:.2} m")).unwrap_or_else(|| "—".into()),
                );
            }
        }
        s
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        write_atomic(&dir.join("report.md"), self.markdown().as_bytes())?;
        write_atomic(&dir.join("metrics.json"), &serde_json::to_vec_pretty(self)?)?;
        Ok(())
    }
}
