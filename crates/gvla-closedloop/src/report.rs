//! Aggregates per strategy (means with scene-bootstrap 95 % intervals), sub-scores per
//! long-tail event kind, and the Markdown and JSON reports.

use std::collections::BTreeMap;
use std::path::Path;

use gvla_core::{mean, percentile};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::engine::LoopConfig;
use crate::extras::{CurveRow, ReplayScene};
use crate::metrics::SceneScores;
use crate::run::{ClosedLoopConfig, StrategyKey};
use crate::sweep::ScaledPick;
use crate::ClosedLoopError;

/// Added to the run's seed for the resampling stream.
const SEED_OFFSET: u64 = 0xc105_ed10;
/// File names of the report.
pub const REPORT_JSON: &str = "closed_loop.json";
pub const REPORT_MD: &str = "closed_loop.md";

/// One strategy's per-scene scores, before aggregation.
#[derive(Debug, Clone)]
pub struct StrategyScores {
    pub key: StrategyKey,
    pub scenes: Vec<SceneScores>,
    pub wall_s: f64,
}

/// A mean over scenes and its scene-bootstrap 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    pub mean: f64,
    pub ci: Option<[f64; 2]>,
}

/// The six scores, in this order everywhere: NC, DAC, TTC, EP, C, PDMS.
pub const SCORES: [&str; 6] = ["NC", "DAC", "TTC", "EP", "C", "PDMS"];

fn values(s: &SceneScores) -> [f64; 6] {
    [s.nc, s.dac, s.ttc, s.ep, s.comfort, s.pdms]
}

/// Means of the six scores over `rows`.
fn means(rows: &[&SceneScores]) -> [f64; 6] {
    let mut m = [0.0; 6];
    for (k, x) in m.iter_mut().enumerate() {
        let v: Vec<f64> = rows.iter().map(|r| values(r)[k]).collect();
        *x = mean(&v).unwrap_or(f64::NAN);
    }
    m
}

/// Percentile intervals of the six means over `resamples` scene resamples (the same
/// draws for every strategy: `seed` fixes them, so strategies are compared paired).
fn bootstrap(rows: &[SceneScores], resamples: usize, seed: u64) -> [Option<[f64; 2]>; 6] {
    let n = rows.len();
    if resamples == 0 || n == 0 {
        return [None; 6];
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(SEED_OFFSET));
    let mut draws: [Vec<f64>; 6] = Default::default();
    for _ in 0..resamples {
        let mut sum = [0.0; 6];
        for _ in 0..n {
            let v = values(&rows[rng.random_range(0..n)]);
            for k in 0..6 {
                sum[k] += v[k];
            }
        }
        for k in 0..6 {
            draws[k].push(sum[k] / n as f64);
        }
    }
    draws.map(|d| Some([percentile(&d, 2.5)?, percentile(&d, 97.5)?]))
}

/// Scores of the scenes of one event kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRow {
    pub scenes: usize,
    /// NC, DAC, TTC, EP, C, PDMS means.
    pub scores: [f64; 6],
}

/// One strategy's aggregate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategyResult {
    pub key: StrategyKey,
    pub label: String,
    /// NC, DAC, TTC, EP, C, PDMS.
    pub scores: Vec<Stat>,
    pub decisions: usize,
    /// Share of decisions routed slow.
    pub activation: Option<f64>,
    pub mean_latency_ms: Option<f64>,
    pub at_fault_collisions: usize,
    /// Per drawn event kind (`none` included).
    pub by_event: BTreeMap<String, EventRow>,
    pub wall_s: f64,
    pub per_scene: Vec<SceneScores>,
}

/// How closely the expert replay followed the expert (the controller's error), m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReplayCheck {
    pub scenes: usize,
    /// Mean over scenes of the per-scene mean position deviation.
    pub mean_deviation_m: f64,
    /// 95th percentile over scenes of the per-scene maximum deviation.
    pub p95_max_deviation_m: f64,
    pub max_deviation_m: f64,
}

impl ReplayCheck {
    /// From per-scene (mean, max) deviations.
    pub fn new(devs: &[(f64, f64)]) -> Self {
        let means: Vec<f64> = devs.iter().map(|d| d.0).collect();
        let maxes: Vec<f64> = devs.iter().map(|d| d.1).collect();
        Self {
            scenes: devs.len(),
            mean_deviation_m: mean(&means).unwrap_or(0.0),
            p95_max_deviation_m: percentile(&maxes, 95.0).unwrap_or(0.0),
            max_deviation_m: maxes.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// The whole run (`closed_loop.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopReport {
    pub region: String,
    pub scenes: usize,
    pub seed: u64,
    /// Scene-time window the scores cover, s.
    pub window_s: [f64; 2],
    pub looping: LoopConfig,
    /// The governor's α, where a governor ran.
    pub threshold: Option<f64>,
    /// The governor's closed-loop slow rate, at which random routing ran.
    pub random_rate: Option<f64>,
    pub bootstrap_resamples: usize,
    pub bootstrap_unit: String,
    pub replay: ReplayCheck,
    pub strategies: Vec<StrategyResult>,
    /// The governor at the curve's extra thresholds (score-vs-activation curve).
    #[serde(default)]
    pub curve: Vec<CurveRow>,
    /// How the latency-scaled governor's α was chosen.
    #[serde(default)]
    pub scaled: Option<ScaledPick>,
    /// The replay picture's scene with its snapshots (not serialised: the picture holds it).
    #[serde(skip)]
    pub picture: Option<ReplayScene>,
}

pub(crate) fn aggregate(s: StrategyScores, resamples: usize, seed: u64) -> StrategyResult {
    let rows: Vec<&SceneScores> = s.scenes.iter().collect();
    let m = means(&rows);
    let ci = bootstrap(&s.scenes, resamples, seed);
    let mut by: BTreeMap<String, Vec<&SceneScores>> = BTreeMap::new();
    for r in &s.scenes {
        by.entry(r.event.clone()).or_default().push(r);
    }
    let decisions: usize = s.scenes.iter().map(|r| r.decisions).sum();
    let slow: usize = s.scenes.iter().map(|r| r.slow_decisions).sum();
    let lat: Vec<f64> = s
        .scenes
        .iter()
        .filter_map(|r| r.mean_latency_ms.map(|l| l * r.decisions as f64))
        .collect();
    StrategyResult {
        key: s.key,
        label: s.key.label().to_string(),
        scores: (0..6)
            .map(|k| Stat {
                mean: m[k],
                ci: ci[k],
            })
            .collect(),
        decisions,
        activation: (decisions > 0).then(|| slow as f64 / decisions as f64),
        mean_latency_ms: (decisions > 0).then(|| lat.iter().sum::<f64>() / decisions as f64),
        at_fault_collisions: s.scenes.iter().map(|r| r.at_fault.len()).sum(),
        by_event: by
            .into_iter()
            .map(|(k, v)| {
                let row = EventRow {
                    scenes: v.len(),
                    scores: means(&v),
                };
                (k, row)
            })
            .collect(),
        wall_s: s.wall_s,
        per_scene: s.scenes,
    }
}

/// Aggregates every strategy's scores into the report.
pub(crate) fn build_report(
    cfg: &ClosedLoopConfig,
    scores: Vec<StrategyScores>,
    replay: ReplayCheck,
    threshold: Option<f64>,
    random_rate: Option<f64>,
) -> Result<ClosedLoopReport, ClosedLoopError> {
    let (first, _) = crate::engine::decision_clock(&cfg.sim);
    Ok(ClosedLoopReport {
        region: cfg.region.as_str().to_string(),
        scenes: cfg.scenes,
        seed: cfg.seed,
        window_s: [first, cfg.sim.scene_s],
        looping: cfg.looping.clone(),
        threshold,
        random_rate,
        bootstrap_resamples: cfg.resamples,
        bootstrap_unit: "scene".into(),
        replay,
        strategies: scores
            .into_iter()
            .map(|s| aggregate(s, cfg.resamples, cfg.seed))
            .collect(),
        curve: Vec::new(),
        scaled: None,
        picture: None,
    })
}

fn cell(s: &Stat) -> String {
    match s.ci {
        Some([lo, hi]) => format!("{:.3} [{lo:.3}, {hi:.3}]", s.mean),
        None => format!("{:.3}", s.mean),
    }
}

fn opt(x: Option<f64>, digits: usize) -> String {
    x.map_or("–".into(), |v| format!("{v:.digits$}"))
}

/// The Markdown report: the strategy table, the per-event PDMS table and the replay check.
pub fn markdown(r: &ClosedLoopReport) -> String {
    let mut md = format!(
        "# Closed loop: {} scenes of `{}`, seed {}\n\nScores over t ∈ [{}, {}] s; 95 % scene-bootstrap intervals ({} resamples). Latency: {:?} × {}.\n\n",
        r.scenes, r.region, r.seed, r.window_s[0], r.window_s[1], r.bootstrap_resamples,
        r.looping.latency, r.looping.latency_scale
    );
    md += "| strategy | NC | DAC | TTC | EP | C | PDMS | activation | mean latency ms | at-fault collisions |\n|---|---|---|---|---|---|---|---|---|---|\n";
    for s in &r.strategies {
        let cells: Vec<String> = s.scores.iter().map(cell).collect();
        md += &format!(
            "| {} | {} | {} | {} | {} |\n",
            s.label,
            cells.join(" | "),
            opt(s.activation, 3),
            opt(s.mean_latency_ms, 1),
            s.at_fault_collisions
        );
    }
    md += "\n## PDMS per long-tail event kind (scenes)\n\n| event | ";
    let names: Vec<&str> = r.strategies.iter().map(|s| s.label.as_str()).collect();
    md += &format!(
        "{} |\n|---|{}\n",
        names.join(" | "),
        "---|".repeat(names.len())
    );
    let events: Vec<&String> = r
        .strategies
        .first()
        .map_or(Vec::new(), |s| s.by_event.keys().collect());
    for e in events {
        let n = r.strategies[0].by_event[e].scenes;
        let cells: Vec<String> = r
            .strategies
            .iter()
            .map(|s| {
                s.by_event
                    .get(e)
                    .map_or("–".into(), |row| format!("{:.3}", row.scores[5]))
            })
            .collect();
        md += &format!("| {e} ({n}) | {} |\n", cells.join(" | "));
    }
    let c = r.replay;
    md += &format!(
        "\nController check (expert replay vs expert, {} scenes): mean deviation {:.3} m, p95 of per-scene max {:.3} m, max {:.3} m.\n",
        c.scenes, c.mean_deviation_m, c.p95_max_deviation_m, c.max_deviation_m
    );
    if let (Some(a), Some(rate)) = (r.threshold, r.random_rate) {
        md += &format!("\nGovernor α = {a:.4}; its closed-loop slow rate {rate:.3} is the random router's rate.\n");
    }
    md + &curve_md(r)
}

fn alpha(a: Option<f64>) -> String {
    a.map_or("+∞ (π_b only)".into(), |a| format!("{a:.4}"))
}

/// The score-vs-activation table and the latency-scaled pick.
fn curve_md(r: &ClosedLoopReport) -> String {
    let mut md = String::new();
    if !r.curve.is_empty() {
        md += "\n## Score vs activation (the governor at other thresholds)\n\n| α | target rate | activation | NC | EP | PDMS |\n|---|---|---|---|---|---|\n";
        for c in &r.curve {
            let s = &c.result;
            md += &format!(
                "| {:.4} | {:.2} | {} | {} | {} | {} |\n",
                c.threshold,
                c.target_rate,
                opt(s.activation, 3),
                cell(&s.scores[0]),
                cell(&s.scores[3]),
                cell(&s.scores[5])
            );
        }
    }
    if let Some(p) = &r.scaled {
        md += &format!(
            "\n## Latency-scaled governor: α re-picked on calibration scenes {}..{}\n\nHighest mean PDMS there, ties within {} to the lower activation.\n\n| α | calibration PDMS | calibration activation | chosen |\n|---|---|---|---|\n",
            p.calib_first,
            p.calib_first + p.calib_scenes,
            crate::sweep::TIE_PDMS
        );
        for (i, c) in p.candidates.iter().enumerate() {
            md += &format!(
                "| {} | {:.3} | {:.3} | {} |\n",
                alpha(c.threshold),
                c.calib_pdms,
                c.calib_activation,
                if i == p.chosen { "✓" } else { "" }
            );
        }
    }
    md
}

/// Writes `closed_loop.json` and `closed_loop.md` into `dir` (each atomically).
pub fn write_report(r: &ClosedLoopReport, dir: &Path) -> Result<(), ClosedLoopError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| ClosedLoopError::Report(format!("{}: {e}", dir.display())))?;
    let json = serde_json::to_vec_pretty(r).map_err(|e| ClosedLoopError::Report(e.to_string()))?;
    gvla_data::write_atomic(&dir.join(REPORT_JSON), &json)?;
    gvla_data::write_atomic(&dir.join(REPORT_MD), markdown(r).as_bytes())?;
    Ok(())
}
