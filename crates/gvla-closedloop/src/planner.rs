//! Who plans in closed loop: one [`Planner`] per strategy. Each returns H waypoints in the
//! body frame of the decision pose, the tier that produced them and the measured wall time.

use std::sync::Arc;
use std::time::Instant;

use gvla_core::{fnv1a64, Context, Horizons, Pose, PoseLog, Waypoint};
use gvla_hybrid::{HybridPolicy, RouteMode};
use gvla_policy::{DecodeOptions, Mode, Policy};
use serde::{Deserialize, Serialize};

use crate::ClosedLoopError;

/// Which tier answered a decision (its latency under a per-tier latency model). A
/// three-tier runtime's latent tier would be one more variant, with its own latency in
/// `LatencyModel::PerTier` (docs/closed-loop.md, "Three-tier"); none is built here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Tier {
    Fast,
    Slow,
    /// The expert's own future (controller check): no thinking, no latency.
    Oracle,
}

/// One decision to plan.
pub struct PlanRequest<'a> {
    pub scene: usize,
    /// Index of the decision within the scene's closed-loop run.
    pub decision: usize,
    pub t_s: f64,
    pub context: &'a Context,
    /// The ego's world pose at `t_s`: the frame the waypoints are read in. Policies see
    /// only `context`; the expert replay needs it to express the expert's path.
    pub pose: Pose,
}

/// One decision's answer.
#[derive(Debug, Clone)]
pub struct Planned {
    pub waypoints: Vec<Waypoint>,
    pub tier: Tier,
    /// Wall time of the call, ms.
    pub measured_ms: f64,
    /// The router's score, where one routed.
    pub score: Option<f32>,
    /// u_{t|t}, where the plan does not start at the ego's pose (`None`: the identity, as
    /// for every policy; the ego-anchored expert replay starts where the expert was).
    pub start: Option<Waypoint>,
}

/// A closed-loop strategy's decision maker.
pub trait Planner: Send + Sync {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError>;
}

/// π_b only: the base policy's fast plan, one complete call.
pub struct FastPolicy(pub Arc<dyn Policy>);

impl Planner for FastPolicy {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        let t = Instant::now();
        let out = self
            .0
            .plan(req.context, Mode::Fast, &DecodeOptions::default())?;
        Ok(Planned {
            waypoints: out.waypoints,
            tier: Tier::Fast,
            measured_ms: t.elapsed().as_secs_f64() * 1e3,
            score: None,
            start: None,
        })
    }
}

/// The hybrid runtime in one route mode: `Slow` is π_s only (with its fast fallback),
/// `Auto` the governor at its calibrated α.
pub struct Hybrid {
    pub hybrid: Arc<HybridPolicy>,
    pub mode: RouteMode,
}

fn hybrid_plan(
    h: &HybridPolicy,
    ctx: &Context,
    mode: RouteMode,
) -> Result<Planned, ClosedLoopError> {
    let t = Instant::now();
    let out = h.plan(ctx, mode, None)?;
    Ok(Planned {
        waypoints: out.waypoints,
        tier: match out.route {
            Mode::Fast => Tier::Fast,
            Mode::Slow => Tier::Slow,
        },
        measured_ms: t.elapsed().as_secs_f64() * 1e3,
        score: Some(out.score),
        start: None,
    })
}

impl Planner for Hybrid {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        hybrid_plan(&self.hybrid, req.context, self.mode)
    }
}

/// Random routing at a given slow rate: a seeded coin per (scene, decision), so a run is
/// reproducible and independent of the order scenes run in.
pub struct RandomRoute {
    pub hybrid: Arc<HybridPolicy>,
    pub rate: f64,
    pub seed: u64,
}

impl RandomRoute {
    /// Whether decision `decision` of scene `scene` goes slow.
    pub fn coin(&self, scene: usize, decision: usize) -> bool {
        let h = fnv1a64(format!("{scene}/{decision}").as_bytes(), self.seed);
        // The top 53 bits as a uniform number in [0, 1).
        ((h >> 11) as f64 / (1u64 << 53) as f64) < self.rate
    }
}

impl Planner for RandomRoute {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        let mode = if self.coin(req.scene, req.decision) {
            RouteMode::Slow
        } else {
            RouteMode::Fast
        };
        hybrid_plan(&self.hybrid, req.context, mode)
    }
}

/// The expert's own future, read from its open-loop run of the same scene.
///
/// `relative_to_expert = false` (the controller check): the expert's logged poses over the
/// next H steps expressed in the body frame of the ego's *current* closed-loop pose, so the
/// ego is asked to be where the expert was and any deviation is the controller's.
/// `true`: u_{t+k|t} exactly as an open-loop decision's `future` holds it (relative to the
/// expert's own pose at t). Re-anchored at the ego's pose every stride, a relative plan
/// has no memory of where the lane is, so small heading errors persist and the path drifts
/// slowly sideways (a real policy corrects that from the image).
pub struct ExpertReplay {
    pub log: PoseLog,
    pub horizons: Horizons,
    pub relative_to_expert: bool,
}

impl Planner for ExpertReplay {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        let h = &self.horizons;
        let at = |t: f64| {
            self.log.at(t).ok_or_else(|| {
                ClosedLoopError::Plan(format!("the expert log ends before t = {t:.2} s"))
            })
        };
        let origin = if self.relative_to_expert {
            at(req.t_s)?
        } else {
            req.pose
        };
        let waypoints = (1..=h.future_steps)
            .map(|k| at(req.t_s + k as f64 * h.dt_s).map(|p| p.relative_to(&origin)))
            .collect::<Result<Vec<_>, _>>()?;
        let start = at(req.t_s)?.relative_to(&origin);
        Ok(Planned {
            waypoints,
            tier: Tier::Oracle,
            measured_ms: 0.0,
            score: None,
            start: Some(start),
        })
    }
}
