//! One scene in closed loop. The expert drives until the first decision (its log is the
//! history every policy sees then); from then on the tracking controller drives the ego
//! along the active plan (before the first plan arrives: its current speed and heading). A decision is requested every stride
//! while the planner is idle; its plan takes effect `latency × latency_scale` after the
//! request (at the first simulation step at or after that time) and until then the ego
//! keeps following its previous plan. A planner still thinking at a stride boundary is
//! not interrupted: the next request waits for the first stride time after its answer.

use gvla_core::{wrap_angle, Context, EventKind, Pose, PoseLog, Waypoint};
use gvla_data::{Contact, EgoCommand, Region, RoadLayout, SceneDriver, SimConfig, TopDown};
use serde::{Deserialize, Serialize};

use crate::controller::{Controller, ControllerConfig, TimedPlan};
use crate::planner::{PlanRequest, Planned, Planner, Tier};
use crate::ClosedLoopError;

/// Float slack for comparing scene times that are multiples of the step.
const EPS: f64 = 1e-9;

/// How long a decision's plan takes to take effect.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum LatencyModel {
    /// The wall time the planner call took (not reproducible run to run).
    Measured,
    /// A configured latency per tier, ms (reproducible). The oracle replay has none.
    PerTier { fast_ms: f64, slow_ms: f64 },
}

/// How the loop runs: latency model, its scale factor, and the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopConfig {
    pub latency: LatencyModel,
    /// Multiplies every latency (e.g. to emulate a slower real VLM).
    pub latency_scale: f64,
    pub controller: ControllerConfig,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            latency: LatencyModel::Measured,
            latency_scale: 1.0,
            controller: ControllerConfig::default(),
        }
    }
}

impl LoopConfig {
    pub fn validate(&self) -> Result<(), ClosedLoopError> {
        self.controller.validate()?;
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !ok(self.latency_scale) {
            return Err(ClosedLoopError::Config(format!(
                "latency scale must be finite and >= 0, got {}",
                self.latency_scale
            )));
        }
        if let LatencyModel::PerTier { fast_ms, slow_ms } = self.latency {
            if !(ok(fast_ms) && ok(slow_ms)) {
                return Err(ClosedLoopError::Config(format!(
                    "per-tier latencies must be finite and >= 0, got fast {fast_ms} ms, slow {slow_ms} ms"
                )));
            }
        }
        Ok(())
    }

    /// The delay of a decision before its plan takes effect, ms (scaled).
    pub fn latency_ms(&self, p: &Planned) -> f64 {
        let raw = match (self.latency, p.tier) {
            (_, Tier::Oracle) => 0.0,
            (LatencyModel::Measured, _) => p.measured_ms,
            (LatencyModel::PerTier { fast_ms, .. }, Tier::Fast) => fast_ms,
            (LatencyModel::PerTier { slow_ms, .. }, Tier::Slow) => slow_ms,
        };
        raw * self.latency_scale
    }
}

/// The ego and its surroundings after one simulation step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub t: f64,
    pub pose: Pose,
    pub v: f64,
    /// Frenet position along the road and left of its right edge, m.
    pub s: f64,
    pub d: f64,
    /// Time to collision ahead (`SceneDriver::time_to_collision`).
    pub ttc: Option<f64>,
    pub off_road_m: f64,
}

/// One decision of a closed-loop run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// Request time, s.
    pub t_s: f64,
    pub tier: Tier,
    /// Wall time of the call, ms.
    pub measured_ms: f64,
    /// The delay applied (latency model × scale), ms.
    pub latency_ms: f64,
    /// Scene time from which the plan drives the ego, s.
    pub effect_s: f64,
    pub score: Option<f32>,
}

/// Everything a run records.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneRun {
    pub scene: usize,
    pub samples: Vec<Sample>,
    pub decisions: Vec<DecisionRecord>,
    pub contacts: Vec<Contact>,
    pub event: EventKind,
    pub event_fired: bool,
    /// When the controller took over from the expert (`None`: the expert drove).
    pub takeover_s: Option<f64>,
    /// Top-down snapshots, where [`Recording::frames_every`] asked for them.
    pub frames: Vec<TopDown>,
    pub layout: Option<RoadLayout>,
}

/// What a run records beyond the scores' samples (replay pictures).
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// A top-down snapshot every this many simulation steps (0: none).
    pub frames_every: usize,
    /// Latencies to apply instead of the latency model's, ms, one per decision in order
    /// (the applied latencies of an earlier run): a measured-latency run is then re-driven
    /// exactly, as long as the planner answers the same.
    pub latencies_ms: Option<Vec<f64>>,
}

impl SceneRun {
    fn start(drv: &SceneDriver, scene: usize) -> Self {
        let mut run = Self {
            scene,
            samples: Vec::new(),
            decisions: Vec::new(),
            contacts: Vec::new(),
            event: EventKind::None,
            event_fired: false,
            takeover_s: None,
            frames: Vec::new(),
            layout: None,
        };
        run.record(drv);
        run
    }

    fn snapshot(&mut self, drv: &SceneDriver, rec: &Recording) {
        if rec.frames_every > 0 && drv.step_index().is_multiple_of(rec.frames_every) {
            self.frames.push(drv.top_down());
            if self.layout.is_none() {
                self.layout = Some(drv.road_layout());
            }
        }
    }

    fn record(&mut self, drv: &SceneDriver) {
        let e = drv.ego();
        self.samples.push(Sample {
            t: drv.t(),
            pose: e.pose,
            v: e.v,
            s: e.s,
            d: e.d,
            ttc: drv.time_to_collision(),
            off_road_m: drv.off_road_m(),
        });
    }

    fn finish(mut self, drv: &SceneDriver) -> Self {
        self.contacts = drv.contacts().to_vec();
        (self.event, self.event_fired) = drv.event();
        self
    }

    /// The ego's pose log (SE(2) interpolation between steps, as in open loop).
    pub fn pose_log(&self) -> Result<PoseLog, ClosedLoopError> {
        let (t, p) = self.samples.iter().map(|s| (s.t, s.pose)).unzip();
        Ok(PoseLog::new(t, p)?)
    }
}

/// The time of the first decision (the first with a full history) and the stride.
pub fn decision_clock(cfg: &SimConfig) -> (f64, f64) {
    let h = &cfg.horizons;
    let first = (h.past_steps() - 1) as f64 * h.dt_s;
    let stride = (h.stride_s / h.dt_s).round().max(1.0) * h.dt_s;
    (first, stride)
}

fn steps(cfg: &SimConfig, secs: f64) -> usize {
    (secs * cfg.log_hz).round() as usize
}

/// The expert alone for `scene_s + extra_s` (the extra time gives the replay its futures).
pub fn run_expert(
    cfg: &SimConfig,
    region: Region,
    scene: usize,
    seed: u64,
    extra_s: f64,
) -> Result<SceneRun, ClosedLoopError> {
    let mut drv = SceneDriver::new(cfg, region, scene, seed)?;
    let mut run = SceneRun::start(&drv, scene);
    for _ in 0..steps(cfg, cfg.scene_s + extra_s) {
        drv.step(None);
        run.record(&drv);
    }
    Ok(run.finish(&drv))
}

/// The policy input at the driver's current time: its image and the ego's history.
fn context(drv: &SceneDriver, run: &SceneRun) -> Result<Context, ClosedLoopError> {
    let h = &drv.config().horizons;
    let log = run.pose_log()?;
    let t = drv.t();
    let at = |t: f64| {
        log.at(t)
            .ok_or_else(|| ClosedLoopError::Plan(format!("no ego pose logged at t = {t:.3} s")))
    };
    let origin = at(t)?;
    let history = (0..h.past_steps())
        .map(|k| at(t - k as f64 * h.dt_s).map(|p| p.relative_to(&origin)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Context::new(drv.render(), history, h)?)
}

/// The path curvature of the last step (to take over from the expert without a jump).
fn last_curvature(run: &SceneRun) -> f64 {
    let n = run.samples.len();
    if n < 2 {
        return 0.0;
    }
    let (a, b) = (run.samples[n - 2].pose, run.samples[n - 1].pose);
    let ds = (b.x - a.x).hypot(b.y - a.y);
    if ds > 0.01 {
        wrap_angle(b.theta - a.theta) / ds
    } else {
        0.0
    }
}

/// The loop's state between steps: the plan driving the ego, the one in flight, and when
/// the next decision may be requested.
struct LoopState {
    active: Option<TimedPlan>,
    pending: Option<(TimedPlan, f64)>,
    controller: Option<Controller>,
    next_request: f64,
}

impl LoopState {
    /// Promotes a pending plan whose latency has elapsed by `t`.
    fn arrive(&mut self, t: f64, run: &mut SceneRun, drv: &SceneDriver, cfg: &ControllerConfig) {
        let due = self.pending.as_ref().is_some_and(|(_, at)| t + EPS >= *at);
        if !due {
            return;
        }
        if let Some((plan, _)) = self.pending.take() {
            if self.controller.is_none() {
                run.takeover_s = Some(t);
                let c = Controller::new(cfg.clone(), drv.ego().a, last_curvature(run));
                self.controller = Some(c);
            }
            self.active = Some(plan);
        }
    }

    fn command(&mut self, drv: &SceneDriver) -> Option<EgoCommand> {
        let (plan, c) = (self.active.as_ref()?, self.controller.as_mut()?);
        Some(c.command(plan, &drv.ego(), drv.t(), drv.dt()))
    }
}

/// Before the first plan arrives there is no previous plan to follow: the controller
/// takes over at the first request and holds the ego's speed and heading (a straight,
/// constant-speed plan), so a slow first answer costs time on the road, not expert driving.
fn hold_course(
    drv: &SceneDriver,
    run: &mut SceneRun,
    state: &mut LoopState,
    cfg: &ControllerConfig,
) -> Result<(), ClosedLoopError> {
    let h = &drv.config().horizons;
    let (t, ego) = (drv.t(), drv.ego());
    let hold: Vec<Waypoint> = (1..=h.future_steps)
        .map(|k| Waypoint::new(ego.v * k as f64 * h.dt_s, 0.0, 0.0))
        .collect();
    state.active = Some(TimedPlan::new(ego.pose, t, h.dt_s, &hold)?);
    state.controller = Some(Controller::new(cfg.clone(), ego.a, last_curvature(run)));
    run.takeover_s = Some(t);
    Ok(())
}

/// Requests one decision at the driver's current time and puts its plan in flight.
fn decide(
    drv: &SceneDriver,
    run: &mut SceneRun,
    planner: &dyn Planner,
    (lc, rec): (&LoopConfig, &Recording),
    state: &mut LoopState,
) -> Result<(), ClosedLoopError> {
    let h = &drv.config().horizons;
    let t = drv.t();
    let ctx = context(drv, run)?;
    let req = PlanRequest {
        scene: run.scene,
        decision: run.decisions.len(),
        t_s: t,
        context: &ctx,
        pose: drv.ego().pose,
    };
    let planned = planner.plan(&req)?;
    if planned.waypoints.len() != h.future_steps {
        return Err(ClosedLoopError::Plan(format!(
            "{} waypoints, the horizons need {}",
            planned.waypoints.len(),
            h.future_steps
        )));
    }
    let origin = drv.ego().pose;
    let mut plan = TimedPlan::new(origin, t, h.dt_s, &planned.waypoints)?;
    if let Some(w) = planned.start.filter(Waypoint::is_finite) {
        plan.poses[0] = origin.compose(&w);
    }
    let replayed = rec
        .latencies_ms
        .as_ref()
        .and_then(|l| l.get(run.decisions.len()));
    let latency_ms = replayed.copied().unwrap_or_else(|| lc.latency_ms(&planned));
    let effect_s = t + latency_ms / 1e3;
    run.decisions.push(DecisionRecord {
        t_s: t,
        tier: planned.tier,
        measured_ms: planned.measured_ms,
        latency_ms,
        effect_s,
        score: planned.score,
    });
    state.pending = Some((plan, effect_s));
    Ok(())
}

/// Scene `scene` driven by `planner` (module docs).
pub fn run_policy(
    cfg: &SimConfig,
    region: Region,
    scene: usize,
    seed: u64,
    planner: &dyn Planner,
    lc: &LoopConfig,
) -> Result<SceneRun, ClosedLoopError> {
    run_recorded(
        cfg,
        region,
        scene,
        seed,
        planner,
        (lc, &Recording::default()),
    )
}

/// [`run_policy`], recording what `rec` asks for.
pub fn run_recorded(
    cfg: &SimConfig,
    region: Region,
    scene: usize,
    seed: u64,
    planner: &dyn Planner,
    (lc, rec): (&LoopConfig, &Recording),
) -> Result<SceneRun, ClosedLoopError> {
    let mut drv = SceneDriver::new(cfg, region, scene, seed)?;
    let mut run = SceneRun::start(&drv, scene);
    run.snapshot(&drv, rec);
    let (first, stride) = decision_clock(cfg);
    let mut state = LoopState {
        active: None,
        pending: None,
        controller: None,
        next_request: first,
    };
    let total = steps(cfg, cfg.scene_s);
    for n in 0..=total {
        if n > 0 {
            let cmd = state.command(&drv);
            drv.step(cmd);
            run.record(&drv);
            run.snapshot(&drv, rec);
        }
        let t = drv.t();
        state.arrive(t, &mut run, &drv, &lc.controller);
        if n < total && state.pending.is_none() && t + EPS >= state.next_request {
            decide(&drv, &mut run, planner, (lc, rec), &mut state).map_err(|e| {
                ClosedLoopError::Decision {
                    scene,
                    t_s: t,
                    source: Box::new(e),
                }
            })?;
            // A zero-latency plan drives from this very step.
            state.arrive(t, &mut run, &drv, &lc.controller);
            if state.controller.is_none() {
                hold_course(&drv, &mut run, &mut state, &lc.controller)?;
            }
            let effect = state.pending.as_ref().map_or(t, |p| p.1);
            // The next stride time after now, and not before the answer arrived.
            while state.next_request <= t + EPS || state.next_request + EPS < effect {
                state.next_request += stride;
            }
        }
    }
    Ok(run.finish(&drv))
}
