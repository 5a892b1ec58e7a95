//! One scene end to end: set up, simulate at `log_hz`, log the ego, render and describe it at
//! each decision time, resample the log onto the t_s grid and cut decisions.

use super::events::{draw_event, Plan};
use super::facts::{maneuver, scene_facts, EgoRecord};
use super::render::render;
use super::setup::{build_road, insert_ego, spawn_pedestrians, spawn_traffic};
use super::world::World;
use crate::decision::encode_png;
use crate::{DataError, Decision, Region, RegionProfile, SimConfig};
use gvla_core::{sample_decisions, EventKind, Pose, PoseLog, SceneFacts};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Simulated time before logging starts, so the traffic settles first.
const WARMUP_S: f64 = 2.0;

/// The result of one simulated scene.
#[derive(Debug, Clone)]
pub struct SceneOutput {
    pub decisions: Vec<Decision>,
    /// Expert collisions (distinct other parties hit).
    pub collisions: Vec<String>,
    /// The event drawn for the scene (it may not have fired).
    pub event: EventKind,
    /// Whether it fired.
    pub event_fired: bool,
    pub simulated_s: f64,
}

/// Seed of scene `index` of `region` under master seed `seed` (SplitMix64 of the three), so
/// scenes are independent and can be generated in any order or in parallel.
pub fn scene_seed(seed: u64, region: Region, index: usize) -> u64 {
    let salt = match region {
        Region::Us => 0x5553_0000_0000_0001u64,
        Region::De => 0x4445_0000_0000_0002u64,
    };
    let mut z = seed ^ salt ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Decision times of a scene: the first with a full history, then every stride while the
/// future still fits.
fn decision_times(cfg: &SimConfig) -> Vec<f64> {
    let h = &cfg.horizons;
    let first = (h.past_steps() - 1) as f64 * h.dt_s;
    let stride = ((h.stride_s / h.dt_s).round().max(1.0)) * h.dt_s;
    let mut out = Vec::new();
    let mut t = first;
    while t + h.future_s() <= cfg.scene_s + 1e-9 {
        out.push(t);
        t += stride;
    }
    out
}

/// Simulates scene `index` of `region` (deterministic in `seed`, `region`, `index`, `cfg`).
pub fn simulate_scene(
    cfg: &SimConfig,
    region: Region,
    index: usize,
    seed: u64,
) -> Result<SceneOutput, DataError> {
    let profile = cfg.profile(region);
    let mut rng = ChaCha8Rng::seed_from_u64(scene_seed(seed, region, index));
    // One RNG stream, drawn in a fixed order: set-up, then the event's updates while the
    // scene runs. The helpers below keep that order (scenes are byte-identical for a seed).
    let (mut world, mut plan) = set_up(cfg, &profile, &mut rng);
    warm_up(cfg, &mut world);
    let log = run_logged(cfg, &profile, &mut rng, &mut world, &mut plan)?;
    let decisions = cut_decisions(cfg, region, index, log)?;
    Ok(SceneOutput {
        decisions,
        collisions: world.collisions.clone(),
        event: plan.kind,
        event_fired: plan.onset.is_some(),
        simulated_s: cfg.scene_s + WARMUP_S,
    })
}

/// The road, traffic, ego, the scene's event and pedestrians, at t = 0 before warm-up.
pub(crate) fn set_up(
    cfg: &SimConfig,
    profile: &RegionProfile,
    rng: &mut ChaCha8Rng,
) -> (World, Plan) {
    let urban = rng.random_bool(profile.urban_fraction.clamp(0.0, 1.0));
    let road = build_road(rng, profile, urban);
    let traffic = spawn_traffic(rng, &road, profile);
    let lanes = road.lanes as i32;
    let mut world = World::new(road, 1.0 / cfg.log_hz, traffic);
    world.lane_change_s = profile.lane_change_s;
    world.keep_right_bias = profile.keep_right_bias;
    let kind = draw_event(rng, &profile.events, urban);
    let ego_lane = if kind == EventKind::OnRampMerge {
        0
    } else {
        rng.random_range(0..lanes)
    };
    insert_ego(&mut world, ego_lane);
    let plan = Plan::setup(rng, &mut world, kind, profile, cfg.raster.ahead_m);
    spawn_pedestrians(rng, &mut world);
    world.sort();
    (world, plan)
}

/// Runs [`WARMUP_S`] of traffic before the clock starts at 0, so it settles first.
pub(crate) fn warm_up(cfg: &SimConfig, world: &mut World) {
    let warm = (WARMUP_S * cfg.log_hz).round() as u64;
    world.t = -(warm as f64) / cfg.log_hz;
    for _ in 0..warm {
        world.step();
    }
    world.t = 0.0;
}

/// What a scene run records: the ego's pose and state at every step, and the rendered
/// image and facts at every decision step.
struct SceneLog {
    ts: Vec<f64>,
    poses: Vec<Pose>,
    recs: Vec<EgoRecord>,
    /// (step, PNG, facts) at each decision time.
    shots: Vec<(usize, Vec<u8>, SceneFacts)>,
}

/// Simulates `scene_s` at `log_hz`, logging the ego every step and rendering it at every
/// decision time.
fn run_logged(
    cfg: &SimConfig,
    profile: &RegionProfile,
    rng: &mut ChaCha8Rng,
    world: &mut World,
    plan: &mut Plan,
) -> Result<SceneLog, DataError> {
    let steps = (cfg.scene_s * cfg.log_hz).round() as usize;
    let times = decision_times(cfg);
    let mut at_decision = times
        .iter()
        .map(|t| (t * cfg.log_hz).round() as usize)
        .peekable();
    let mut log = SceneLog {
        ts: Vec::new(),
        poses: Vec::new(),
        recs: Vec::new(),
        shots: Vec::new(),
    };
    for n in 0..=steps {
        plan.update(rng, world, profile);
        if n > 0 {
            world.step();
            world.t = n as f64 / cfg.log_hz;
        } else {
            world.sort();
        }
        record_ego(world, &mut log);
        if at_decision.peek() == Some(&n) {
            at_decision.next();
            let img = render(world, &cfg.raster, &profile.markings);
            let mut facts = scene_facts(world);
            facts.event = if plan.active(world) {
                plan.kind
            } else {
                EventKind::None
            };
            log.shots.push((n, encode_png(&img)?, facts));
        }
    }
    Ok(log)
}

/// Appends the ego's current pose and state to the log.
fn record_ego(world: &World, log: &mut SceneLog) {
    let e = world.ego();
    log.ts.push(world.t);
    log.poses.push(ego_pose(world));
    let lane_change =
        e.lc.map_or(0, |lc| if lc.to_d > lc.from_d { 1 } else { -1 });
    log.recs.push(EgoRecord {
        t: world.t,
        v: e.v,
        a: e.a,
        lane_change,
        constraint: e.constraint,
    });
}

/// The ego's world pose: its Frenet position on the road, heading = road heading + yaw.
pub(crate) fn ego_pose(world: &World) -> Pose {
    let e = world.ego();
    let (x, y) = world.road.world(e.s, e.d);
    Pose::new(x, y, world.road.heading(e.s) + e.yaw)
}

/// Resamples the ego log onto the t_s grid and cuts one decision per rendered decision time.
fn cut_decisions(
    cfg: &SimConfig,
    region: Region,
    index: usize,
    log: SceneLog,
) -> Result<Vec<Decision>, DataError> {
    let pose_log = PoseLog::new(log.ts, log.poses)?;
    let (t0, grid) = pose_log.resample(cfg.horizons.dt_s)?;
    let windows = sample_decisions(&grid, t0, &cfg.horizons);
    let scene_id = format!("{}-{index:06}", region.as_str());
    if windows.len() != log.shots.len() {
        return Err(DataError::Config(format!(
            "{scene_id}: {} decision windows but {} rendered decision times (log_hz must put every decision time on a step)",
            windows.len(),
            log.shots.len()
        )));
    }
    let mut decisions = Vec::with_capacity(windows.len());
    for (k, (win, (n, png, mut facts))) in windows.into_iter().zip(log.shots).enumerate() {
        if ((win.t_s * cfg.log_hz).round() as usize) != n {
            return Err(DataError::Config(format!(
                "decision {k} of {scene_id}: grid time {} is not step {n}",
                win.t_s
            )));
        }
        facts.maneuver = maneuver(&log.recs, n, cfg.horizons.future_s());
        decisions.push(Decision {
            id: format!("{scene_id}-{k:02}"),
            scene_id: scene_id.clone(),
            region: region.as_str().to_string(),
            t_s: win.t_s,
            history: win.history,
            future: win.future,
            image_png: png,
            facts,
        });
    }
    Ok(decisions)
}
