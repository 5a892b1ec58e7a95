//! Every strategy over the same scenes in one run: the expert (upper bound), the expert's
//! own future replayed through the controller (controller check), π_b only, π_s only, the
//! governor hybrid at its calibrated α, and random routing at the governor's closed-loop
//! slow rate.

use std::ops::Range;
use std::sync::Arc;
use std::time::Instant;

use gvla_core::{Progress, ProgressTask};
use gvla_data::{Region, SimConfig};
use gvla_hybrid::{HybridPolicy, RouteMode};
use gvla_policy::Policy;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::engine::{decision_clock, run_expert, run_policy, LatencyModel, LoopConfig, SceneRun};
use crate::extras::{extras, Extras};
use crate::metrics::{deviation, score_scene, SceneScores};
use crate::planner::{ExpertReplay, FastPolicy, Hybrid, Planner, RandomRoute};
use crate::report::{build_report, ClosedLoopReport, ReplayCheck, StrategyScores};
use crate::ClosedLoopError;

/// A closed-loop strategy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StrategyKey {
    Expert,
    ExpertReplay,
    BaseOnly,
    SlowOnly,
    Random,
    Governor,
    /// The governor at another α (a point of the score-vs-activation curve).
    GovernorAt,
    /// The governor at its α re-picked in closed loop under the run's latency (`sweep`).
    GovernorScaled,
}

impl StrategyKey {
    pub fn label(self) -> &'static str {
        match self {
            Self::Expert => "expert (upper bound)",
            Self::ExpertReplay => "expert replay (controller check)",
            Self::BaseOnly => "π_b only",
            Self::SlowOnly => "π_s only",
            Self::Random => "random at the governor's rate",
            Self::Governor => "governor (calibrated α)",
            Self::GovernorAt => "governor at α",
            Self::GovernorScaled => "governor (α re-picked for this latency)",
        }
    }
}

/// What a closed-loop run covers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopConfig {
    pub sim: SimConfig,
    pub region: Region,
    pub scenes: usize,
    pub seed: u64,
    pub looping: LoopConfig,
    /// Scene-bootstrap resamples for the 95 % intervals (0: none).
    pub resamples: usize,
    /// Target activation rates of the score-vs-activation curve's extra thresholds (empty:
    /// no curve beyond π_b only, the governor and π_s only).
    #[serde(default)]
    pub curve_rates: Vec<f64>,
    /// Calibration scenes of the latency-scaled governor (0: not run); `sweep` module docs.
    #[serde(default)]
    pub calib_scenes: usize,
    /// Re-drive one scene under π_b only and the governor with top-down snapshots.
    #[serde(default)]
    pub picture: bool,
}

/// The policies the model strategies run: without a hybrid (no governor), only π_b.
pub struct Policies {
    pub base: Arc<dyn Policy>,
    pub hybrid: Option<Arc<HybridPolicy>>,
}

/// Maps `scenes` through `f`, in parallel where `parallel` (results in scene order).
pub(crate) fn map_scenes<T: Send>(
    scenes: Range<usize>,
    parallel: bool,
    task: &dyn ProgressTask,
    f: impl Fn(usize) -> Result<T, ClosedLoopError> + Sync + Send,
) -> Result<Vec<T>, ClosedLoopError> {
    let g = |i| {
        let r = f(i);
        task.advance(1);
        r
    };
    if parallel {
        scenes.into_par_iter().map(g).collect()
    } else {
        scenes.map(g).collect()
    }
}

pub(crate) struct Ctx<'a> {
    pub cfg: &'a ClosedLoopConfig,
    pub experts: &'a [SceneRun],
    pub task: &'a dyn ProgressTask,
    pub win: (f64, f64),
}

impl Ctx<'_> {
    /// Runs `key` on every scene (`planner` per scene) and scores it.
    pub fn strategy<P: Planner>(
        &self,
        key: StrategyKey,
        parallel: bool,
        planner: impl Fn(usize) -> Result<P, ClosedLoopError> + Sync + Send,
    ) -> Result<(StrategyScores, Vec<SceneRun>), ClosedLoopError> {
        let c = self.cfg;
        let start = Instant::now();
        let runs = map_scenes(0..c.scenes, parallel, self.task, |i| {
            run_policy(&c.sim, c.region, i, c.seed, &planner(i)?, &c.looping)
        })?;
        let wall_s = start.elapsed().as_secs_f64();
        let scores = self.score(&runs);
        Ok((
            StrategyScores {
                key,
                scenes: scores,
                wall_s,
            },
            runs,
        ))
    }

    pub fn score(&self, runs: &[SceneRun]) -> Vec<SceneScores> {
        runs.iter()
            .zip(self.experts)
            .map(|(r, e)| score_scene(r, e, self.win, self.cfg.sim.log_hz))
            .collect()
    }
}

fn replay_check(runs: &[SceneRun], experts: &[SceneRun], win: (f64, f64)) -> ReplayCheck {
    let devs: Vec<(f64, f64)> = runs
        .iter()
        .zip(experts)
        .map(|(r, e)| deviation(r, e, win))
        .collect();
    ReplayCheck::new(&devs)
}

fn validate(cfg: &ClosedLoopConfig) -> Result<(), ClosedLoopError> {
    cfg.sim.validate()?;
    cfg.looping.validate()?;
    if cfg.scenes == 0 {
        return Err(ClosedLoopError::Config(
            "--scenes must be at least 1".into(),
        ));
    }
    if let Some(r) = cfg.curve_rates.iter().find(|r| !(0.0..=1.0).contains(*r)) {
        return Err(ClosedLoopError::Config(format!(
            "curve rates must lie in [0, 1], got {r}"
        )));
    }
    Ok(())
}

/// Runs every strategy `policies` allows on scenes `0..cfg.scenes` (module docs).
pub fn run_closed_loop(
    cfg: &ClosedLoopConfig,
    policies: Option<&Policies>,
    progress: &dyn Progress,
) -> Result<ClosedLoopReport, ClosedLoopError> {
    validate(cfg)?;
    let task = progress.task("closed loop", planned_runs(cfg, policies));
    let (first, _) = decision_clock(&cfg.sim);
    let h = cfg.sim.horizons.clone();
    let start = Instant::now();
    let experts = map_scenes(0..cfg.scenes, true, &*task, |i| {
        run_expert(&cfg.sim, cfg.region, i, cfg.seed, h.future_s())
    })?;
    let expert_wall = start.elapsed().as_secs_f64();
    let ctx = Ctx {
        cfg,
        experts: &experts,
        task: &*task,
        win: (first, cfg.sim.scene_s),
    };
    let mut out = vec![StrategyScores {
        key: StrategyKey::Expert,
        scenes: ctx.score(&experts),
        wall_s: expert_wall,
    }];
    let (replay, runs) = ctx.strategy(StrategyKey::ExpertReplay, true, |i| {
        Ok(ExpertReplay {
            log: experts[i].pose_log()?,
            horizons: h.clone(),
            relative_to_expert: false,
        })
    })?;
    out.push(replay);
    let check = replay_check(&runs, &experts, ctx.win);
    let mut extra = Extras::default();
    if let Some(p) = policies {
        let runs = model_strategies(&ctx, p, &mut out)?;
        if let (Some(h), Some(m)) = (&p.hybrid, runs) {
            extra = extras(&ctx, h, &m, &mut out)?;
        }
    }
    let threshold = policies
        .and_then(|p| p.hybrid.as_ref())
        .map(|h| h.router().threshold());
    let rate = extra.random_rate;
    let mut report = build_report(cfg, out, check, threshold, rate)?;
    extra.into_report(&mut report, cfg);
    Ok(report)
}

/// Scene runs the progress bar counts: on the evaluated scenes the expert, its replay, the
/// four model strategies and the curve; on the calibration scenes the expert, the
/// governor, π_b and the curve; two re-driven scenes for the picture.
fn planned_runs(cfg: &ClosedLoopConfig, policies: Option<&Policies>) -> u64 {
    let k = cfg.curve_rates.len();
    let hybrid = policies.is_some_and(|p| p.hybrid.is_some());
    let models = match (policies, hybrid) {
        (None, _) => 0,
        (Some(_), false) => 1,
        (Some(_), true) => 4 + k,
    };
    let calib = if hybrid {
        cfg.calib_scenes * (3 + k)
    } else {
        0
    };
    let picture = if cfg.picture { 2 } else { 0 };
    (cfg.scenes * (2 + models) + calib + picture) as u64
}

/// The runs of π_b only and the governor, which the curve, the latency-scaled pick and the
/// picture build on.
pub(crate) struct ModelRuns {
    pub base: Vec<SceneRun>,
    pub governor: Vec<SceneRun>,
    pub rate: f64,
}

/// Whether scenes may run in parallel: measured latencies are only honest one decision at
/// a time.
pub(crate) fn parallel(cfg: &ClosedLoopConfig) -> bool {
    matches!(cfg.looping.latency, LatencyModel::PerTier { .. })
}

/// π_b, and with a hybrid π_s, the governor and random routing at its rate.
fn model_strategies(
    ctx: &Ctx<'_>,
    p: &Policies,
    out: &mut Vec<StrategyScores>,
) -> Result<Option<ModelRuns>, ClosedLoopError> {
    let parallel = parallel(ctx.cfg);
    let base = p.base.clone();
    let (s, base_runs) = ctx.strategy(StrategyKey::BaseOnly, parallel, |_| {
        Ok(FastPolicy(base.clone()))
    })?;
    out.push(s);
    let Some(hybrid) = &p.hybrid else {
        return Ok(None);
    };
    let with_mode = |mode| {
        move |_| {
            Ok(Hybrid {
                hybrid: hybrid.clone(),
                mode,
            })
        }
    };
    let (s, _) = ctx.strategy(StrategyKey::SlowOnly, parallel, with_mode(RouteMode::Slow))?;
    out.push(s);
    let (gov, gov_runs) =
        ctx.strategy(StrategyKey::Governor, parallel, with_mode(RouteMode::Auto))?;
    let (slow, all) = gov
        .scenes
        .iter()
        .fold((0, 0), |(s, a), r| (s + r.slow_decisions, a + r.decisions));
    let rate = if all > 0 {
        slow as f64 / all as f64
    } else {
        0.0
    };
    out.push(gov);
    let seed = ctx.cfg.seed;
    let (s, _) = ctx.strategy(StrategyKey::Random, parallel, |_| {
        Ok(RandomRoute {
            hybrid: hybrid.clone(),
            rate,
            seed,
        })
    })?;
    out.push(s);
    Ok(Some(ModelRuns {
        base: base_runs,
        governor: gov_runs,
        rate,
    }))
}
