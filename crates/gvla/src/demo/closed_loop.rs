//! The demo's last stage: the trained π_b, π_s and the calibrated governor driven in closed
//! loop on `de` scenes (docs/closed-loop.md), after the report. Its table goes into
//! `report.md` between two markers, rewritten on every run, so a cached report stage and a
//! rerun closed-loop stage (or the reverse) always leave one current section.

use super::flow::Ctx;
use super::stages::{Done, Stages};
use anyhow::{Context as _, Result};
use gvla_closedloop::{
    markdown, run_closed_loop, write_report, ClosedLoopConfig, LatencyModel, LoopConfig, Policies,
};
use gvla_data::{write_atomic, Region};
use gvla_governor::load_router;
use gvla_hybrid::HybridPolicy;
use gvla_policy::{MicroVla, Policy};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

const BEGIN: &str = "<!-- closed-loop: begin -->";
const END: &str = "<!-- closed-loop: end -->";

/// The closed-loop stage's settings (`closed_loop` in the demo config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClosedLoopPreset {
    /// Evaluated `de` scenes (scene i of the demo's `de` data); 0 skips the stage.
    pub scenes: usize,
    /// Calibration scenes of the latency-scaled governor (after the evaluated ones); 0: none.
    pub calib_scenes: usize,
    /// Extra governor thresholds of the score-vs-activation curve (target rates).
    pub curve_rates: Vec<f64>,
    /// Per-tier latencies, ms (both or neither); without them each call's measured time.
    pub fast_ms: Option<f64>,
    pub slow_ms: Option<f64>,
    pub latency_scale: f64,
    pub resamples: usize,
    /// The replay picture and the curve.
    pub pictures: bool,
}

impl Default for ClosedLoopPreset {
    fn default() -> Self {
        Self {
            scenes: 100,
            calib_scenes: 0,
            // The curve's extra thresholds cost a full pass each; the demo draws its curve
            // through π_b only, the governor, random routing and π_s only.
            curve_rates: Vec::new(),
            fast_ms: None,
            slow_ms: None,
            latency_scale: 1.0,
            resamples: 1000,
            pictures: true,
        }
    }
}

impl ClosedLoopPreset {
    /// CI-sized: a few scenes.
    pub fn quick() -> Self {
        Self {
            scenes: 20,
            resamples: 200,
            ..Self::default()
        }
    }
}

/// What the stage records (and re-inserts into `report.md` when cached).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClosedLoopSummary {
    pub scenes: usize,
    pub markdown: String,
}

fn latency(p: &ClosedLoopPreset) -> Result<LatencyModel> {
    match (p.fast_ms, p.slow_ms) {
        (Some(fast_ms), Some(slow_ms)) => Ok(LatencyModel::PerTier { fast_ms, slow_ms }),
        (None, None) => Ok(LatencyModel::Measured),
        _ => anyhow::bail!("closed_loop: set both fast_ms and slow_ms, or neither"),
    }
}

impl Ctx<'_> {
    /// π_b, π_s and the calibrated governor in closed loop on `de` (module docs).
    pub fn closed_loop(
        &self,
        st: &mut Stages,
        deps: (&str, &str),
        de_seed: u64,
    ) -> Result<Done<Option<ClosedLoopSummary>>> {
        let (cfg, l) = (self.cfg, self.l);
        let p = &cfg.closed_loop;
        st.run("closed-loop-de", &(deps, &cfg.sim, de_seed, p), || {
            if p.scenes == 0 {
                return Ok(None);
            }
            let base: Arc<dyn Policy> = Arc::new(MicroVla::load(&l.model("base"))?);
            let reasoner: Arc<dyn Policy> = Arc::new(MicroVla::load(&l.model("reasoner"))?);
            let router = load_router(&l.root.join("governor"))?;
            let hybrid = HybridPolicy::builder(base.clone(), Arc::from(router))
                .reasoner(reasoner)
                .build()?;
            let run = ClosedLoopConfig {
                sim: cfg.sim.clone(),
                region: Region::De,
                scenes: p.scenes,
                seed: de_seed,
                looping: LoopConfig {
                    latency: latency(p)?,
                    latency_scale: p.latency_scale,
                    ..LoopConfig::default()
                },
                resamples: p.resamples,
                curve_rates: p.curve_rates.clone(),
                calib_scenes: p.calib_scenes,
                picture: p.pictures,
            };
            let policies = Policies {
                base,
                hybrid: Some(Arc::new(hybrid)),
            };
            let bars = crate::progress::progress(!self.progress);
            let report = run_closed_loop(&run, Some(&policies), &*bars)?;
            let dir = l.root.join("closed_loop");
            write_report(&report, &dir)?;
            if p.pictures {
                crate::closed_loop_plots::write_pictures(&report, &dir)?;
            }
            Ok(Some(ClosedLoopSummary {
                scenes: p.scenes,
                markdown: markdown(&report),
            }))
        })
    }
}

/// Runs the stage and puts its table into the report and on the terminal.
pub fn last_stage(cx: &Ctx<'_>, st: &mut Stages, deps: (&str, &str)) -> Result<()> {
    let cl = cx.closed_loop(st, deps, super::flow::de_seed(cx.cfg))?;
    if let Some(s) = &cl.summary {
        let stage = st.log().last().map(|g| (g.seconds, g.cached));
        insert_into_report(&cx.l.root, s, stage)?;
        println!("{}", s.markdown);
    }
    Ok(())
}

/// `report.md` with the closed-loop section (between the markers) replaced by `section`.
fn with_section(report: &str, section: &str) -> String {
    let mut out = match (report.find(BEGIN), report.find(END)) {
        (Some(a), Some(b)) if b > a => {
            let rest = &report[b + END.len()..];
            format!(
                "{}{}",
                &report[..a],
                rest.strip_prefix('\n').unwrap_or(rest)
            )
        }
        _ => report.to_string(),
    };
    if !out.ends_with('\n') {
        out.push('\n');
    }
    format!("{out}{BEGIN}\n{section}{END}\n")
}

/// Inserts the stage's table into `dir/report.md` (module docs); `stage` is the stage's
/// time as it ran and whether this run took it from the cache.
pub fn insert_into_report(
    dir: &Path,
    s: &ClosedLoopSummary,
    stage: Option<(f64, bool)>,
) -> Result<()> {
    let path = dir.join("report.md");
    let old =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    // The closed-loop report's own title becomes a section of the demo report.
    let body = s
        .markdown
        .replacen("# Closed loop", "## Closed loop", 1)
        .replace("\n## ", "\n### ");
    let time = stage.map_or(String::new(), |(secs, cached)| {
        let how = if cached { ", cached in this run" } else { "" };
        format!(" Stage time {secs:.0} s{how}.")
    });
    let section = format!(
        "\n{body}\nPictures and every per-scene score: `closed_loop/` (docs/closed-loop.md defines the scores).{time}\n"
    );
    write_atomic(&path, with_section(&old, &section).as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_section_is_replaced_not_repeated() {
        let once = with_section("# Report\n\ntext\n", "A\n");
        let twice = with_section(&once, "B\n");
        assert_eq!(twice, format!("# Report\n\ntext\n{BEGIN}\nB\n{END}\n"));
    }
}
