//! What a run adds beyond the fixed strategies: the score-vs-activation curve, the
//! latency-scaled governor (its α re-picked on calibration scenes, `sweep` module docs) and
//! the scene re-driven with top-down snapshots for the replay picture.

use std::ops::Range;
use std::sync::Arc;

use gvla_data::RoadLayout;
use gvla_hybrid::{HybridPolicy, RouteMode};
use serde::{Deserialize, Serialize};

use crate::engine::{run_expert, run_recorded, Recording, SceneRun};
use crate::metrics::{score_scene, SceneScores};
use crate::planner::{FastPolicy, Hybrid, Planner};
use crate::report::{aggregate, ClosedLoopReport, StrategyResult, StrategyScores};
use crate::run::{map_scenes, parallel, ClosedLoopConfig, Ctx, ModelRuns, StrategyKey};
use crate::sweep::{threshold_for_rate, with_threshold, Candidate, ScaledPick};
use crate::ClosedLoopError;

/// Simulation steps between two top-down snapshots of the picture (0.1 s at 30 Hz).
const FRAMES_EVERY: usize = 3;

/// One point of the score-vs-activation curve beyond the fixed strategies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    pub threshold: f64,
    /// The activation the threshold was read off for (on the scores it was read from).
    pub target_rate: f64,
    pub result: StrategyResult,
}

/// One strategy's drive of the picture's scene.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayRun {
    pub key: StrategyKey,
    pub run: SceneRun,
    pub scores: SceneScores,
}

/// The scene of the replay picture, re-driven with top-down snapshots.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayScene {
    pub scene: usize,
    /// Why this scene (which strategy collided, or the largest PDMS gap).
    pub why: String,
    pub layout: Option<RoadLayout>,
    pub runs: Vec<ReplayRun>,
}

/// Everything [`extras`] found, folded into the report by [`Extras::into_report`].
#[derive(Default)]
pub(crate) struct Extras {
    pub random_rate: Option<f64>,
    curve: Vec<(f64, f64, StrategyScores)>,
    scaled: Option<ScaledPick>,
    picture: Option<ReplayScene>,
}

impl Extras {
    pub fn into_report(self, r: &mut ClosedLoopReport, cfg: &ClosedLoopConfig) {
        r.curve = self
            .curve
            .into_iter()
            .map(|(threshold, target_rate, s)| {
                let mut result = aggregate(s, cfg.resamples, cfg.seed);
                result.label = format!("governor at α = {threshold:.4}");
                CurveRow {
                    threshold,
                    target_rate,
                    result,
                }
            })
            .collect();
        r.scaled = self.scaled;
        r.picture = self.picture;
    }
}

/// Every decision score of `runs`.
fn scores_of(runs: &[SceneRun]) -> Vec<f64> {
    runs.iter()
        .flat_map(|r| r.decisions.iter().filter_map(|d| d.score.map(f64::from)))
        .collect()
}

/// The curve, the latency-scaled pick and the picture (module docs).
pub(crate) fn extras(
    ctx: &Ctx<'_>,
    hybrid: &Arc<HybridPolicy>,
    m: &ModelRuns,
    out: &mut Vec<StrategyScores>,
) -> Result<Extras, ClosedLoopError> {
    let cfg = ctx.cfg;
    let calib = Calib::new(ctx, hybrid)?;
    // Thresholds read off the calibration scenes' scores where there are some, so the
    // latency-scaled pick never sees an evaluated scene.
    let scores = calib
        .as_ref()
        .map_or_else(|| scores_of(&m.governor), |c| scores_of(&c.governor));
    let mut thresholds = Vec::new();
    for &rate in &cfg.curve_rates {
        if let Some(a) = threshold_for_rate(&scores, rate) {
            thresholds.push((a, rate));
        }
    }
    let mut curve = Vec::new();
    for &(a, rate) in &thresholds {
        let h = Arc::new(with_threshold(hybrid, a)?);
        let (s, _) = ctx.strategy(StrategyKey::GovernorAt, parallel(cfg), |_| {
            Ok(Hybrid {
                hybrid: h.clone(),
                mode: RouteMode::Auto,
            })
        })?;
        curve.push((a, rate, s));
    }
    let mut scaled = None;
    if let Some(c) = &calib {
        let pick = c.pick(ctx, hybrid, &thresholds)?;
        if let Some(row) = scaled_row(&pick, out, &curve) {
            out.push(row);
        }
        scaled = Some(pick);
    }
    let picture = if cfg.picture {
        Some(picture(ctx, hybrid, m, out)?)
    } else {
        None
    };
    Ok(Extras {
        random_rate: Some(m.rate),
        curve,
        scaled,
        picture,
    })
}

/// The evaluated scenes' row of the chosen candidate, relabelled: every candidate already
/// ran on them (π_b only, the governor or a curve point), so nothing runs twice.
fn scaled_row(
    pick: &ScaledPick,
    out: &[StrategyScores],
    curve: &[(f64, f64, StrategyScores)],
) -> Option<StrategyScores> {
    let from = match pick.threshold() {
        None => out.iter().find(|s| s.key == StrategyKey::BaseOnly),
        Some(a) => curve
            .iter()
            .find(|c| c.0 == a)
            .map(|c| &c.2)
            .or_else(|| out.iter().find(|s| s.key == StrategyKey::Governor)),
    }?;
    Some(StrategyScores {
        key: StrategyKey::GovernorScaled,
        ..from.clone()
    })
}

/// The calibration scenes: their expert runs and the governor's run at its α.
struct Calib {
    range: Range<usize>,
    experts: Vec<SceneRun>,
    governor: Vec<SceneRun>,
}

impl Calib {
    fn new(ctx: &Ctx<'_>, hybrid: &Arc<HybridPolicy>) -> Result<Option<Self>, ClosedLoopError> {
        let cfg = ctx.cfg;
        if cfg.calib_scenes == 0 {
            return Ok(None);
        }
        let range = cfg.scenes..cfg.scenes + cfg.calib_scenes;
        let future_s = cfg.sim.horizons.future_s();
        let experts = map_scenes(range.clone(), true, ctx.task, |i| {
            run_expert(&cfg.sim, cfg.region, i, cfg.seed, future_s)
        })?;
        let mut c = Self {
            range,
            experts,
            governor: Vec::new(),
        };
        c.governor = c.runs(
            ctx,
            &Hybrid {
                hybrid: hybrid.clone(),
                mode: RouteMode::Auto,
            },
        )?;
        Ok(Some(c))
    }

    fn runs(&self, ctx: &Ctx<'_>, planner: &dyn Planner) -> Result<Vec<SceneRun>, ClosedLoopError> {
        let cfg = ctx.cfg;
        map_scenes(self.range.clone(), parallel(cfg), ctx.task, |i| {
            run_recorded(
                &cfg.sim,
                cfg.region,
                i,
                cfg.seed,
                planner,
                (&cfg.looping, &Recording::default()),
            )
        })
    }

    /// Mean PDMS and activation of `runs` on these scenes.
    fn candidate(&self, ctx: &Ctx<'_>, threshold: Option<f64>, runs: &[SceneRun]) -> Candidate {
        let s: Vec<SceneScores> = runs
            .iter()
            .zip(&self.experts)
            .map(|(r, e)| score_scene(r, e, ctx.win, ctx.cfg.sim.log_hz))
            .collect();
        let n = s.len().max(1) as f64;
        let (slow, all) = s
            .iter()
            .fold((0, 0), |(a, b), r| (a + r.slow_decisions, b + r.decisions));
        Candidate {
            threshold,
            calib_pdms: s.iter().map(|r| r.pdms).sum::<f64>() / n,
            calib_activation: if all > 0 {
                slow as f64 / all as f64
            } else {
                0.0
            },
        }
    }

    /// π_b only, the calibrated α and every curve threshold on these scenes; the rule.
    fn pick(
        &self,
        ctx: &Ctx<'_>,
        hybrid: &Arc<HybridPolicy>,
        thresholds: &[(f64, f64)],
    ) -> Result<ScaledPick, ClosedLoopError> {
        let base = self.runs(ctx, &FastPolicy(hybrid.base().clone()))?;
        let mut cands = vec![
            self.candidate(ctx, None, &base),
            self.candidate(ctx, Some(hybrid.router().threshold()), &self.governor),
        ];
        for &(a, _) in thresholds {
            let h = Arc::new(with_threshold(hybrid, a)?);
            let runs = self.runs(
                ctx,
                &Hybrid {
                    hybrid: h,
                    mode: RouteMode::Auto,
                },
            )?;
            cands.push(self.candidate(ctx, Some(a), &runs));
        }
        Ok(ScaledPick::pick(self.range.start, self.range.len(), cands))
    }
}

/// The scene where π_b only and the governor differ most: one collided (at fault) and the
/// other did not, else the largest PDMS gap (the first scene on ties).
fn choose_scene(base: &[SceneScores], gov: &[SceneScores]) -> (usize, String) {
    let key = |i: usize| {
        let (b, g) = (&base[i], &gov[i]);
        let differs = (b.nc < 1.0) != (g.nc < 1.0);
        (u8::from(differs), (b.pdms - g.pdms).abs())
    };
    let best = (0..base.len().min(gov.len()))
        .max_by(|&a, &b| {
            key(a)
                .partial_cmp(&key(b))
                .unwrap_or(std::cmp::Ordering::Equal)
                .then(b.cmp(&a))
        })
        .unwrap_or(0);
    let why = match (base.get(best), gov.get(best)) {
        (Some(b), Some(g)) if b.nc < 1.0 && g.nc >= 1.0 => "π_b collided, the governor did not",
        (Some(b), Some(g)) if g.nc < 1.0 && b.nc >= 1.0 => "the governor collided, π_b did not",
        _ => "the largest PDMS gap between π_b and the governor",
    };
    (best, why.to_string())
}

/// Re-drives the chosen scene under π_b only and the governor with snapshots, applying the
/// latencies the evaluated runs applied, so the picture shows those runs.
fn picture(
    ctx: &Ctx<'_>,
    hybrid: &Arc<HybridPolicy>,
    m: &ModelRuns,
    out: &[StrategyScores],
) -> Result<ReplayScene, ClosedLoopError> {
    let of = |k| {
        out.iter()
            .find(|s| s.key == k)
            .map_or(&[][..], |s| &s.scenes[..])
    };
    let (scene, why) = choose_scene(of(StrategyKey::BaseOnly), of(StrategyKey::Governor));
    let cfg = ctx.cfg;
    let fast = FastPolicy(hybrid.base().clone());
    let gov = Hybrid {
        hybrid: hybrid.clone(),
        mode: RouteMode::Auto,
    };
    let plans: [(StrategyKey, &dyn Planner, &[SceneRun]); 2] = [
        (StrategyKey::BaseOnly, &fast, &m.base),
        (StrategyKey::Governor, &gov, &m.governor),
    ];
    let mut runs = Vec::new();
    for (key, planner, earlier) in plans {
        let rec = Recording {
            frames_every: FRAMES_EVERY,
            latencies_ms: earlier
                .get(scene)
                .map(|r| r.decisions.iter().map(|d| d.latency_ms).collect()),
        };
        let run = run_recorded(
            &cfg.sim,
            cfg.region,
            scene,
            cfg.seed,
            planner,
            (&cfg.looping, &rec),
        )?;
        ctx.task.advance(1);
        let expert = ctx
            .experts
            .get(scene)
            .ok_or_else(|| ClosedLoopError::Report(format!("no expert run of scene {scene}")))?;
        let scores = score_scene(&run, expert, ctx.win, cfg.sim.log_hz);
        runs.push(ReplayRun { key, run, scores });
    }
    Ok(ReplayScene {
        scene,
        why,
        layout: runs.first().and_then(|r| r.run.layout.clone()),
        runs,
    })
}
