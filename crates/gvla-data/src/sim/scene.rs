//! One scene end to end: set up, simulate at `log_hz`, log the ego, render and describe it at
//! each decision time, resample the log onto the t_s grid and cut decisions.

use super::events::{draw_event, Plan};
use super::facts::{maneuver, scene_facts, EgoRecord};
use super::render::render;
use super::setup::{build_road, insert_ego, spawn_pedestrians, spawn_traffic};
use super::world::World;
use crate::decision::encode_png;
use crate::{DataError, Decision, Region, SimConfig};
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
    let urban = rng.random_bool(profile.urban_fraction.clamp(0.0, 1.0));
    let road = build_road(&mut rng, profile, urban);
    let traffic = spawn_traffic(&mut rng, &road, profile);
    let lanes = road.lanes as i32;
    let mut world = World::new(road, 1.0 / cfg.log_hz, traffic);
    world.lane_change_s = profile.lane_change_s;
    world.keep_right_bias = profile.keep_right_bias;
    let kind = draw_event(&mut rng, &profile.events, urban);
    let ego_lane = if kind == EventKind::OnRampMerge {
        0
    } else {
        rng.random_range(0..lanes)
    };
    insert_ego(&mut world, ego_lane);
    let mut plan = Plan::setup(&mut rng, &mut world, kind, profile, cfg.raster.ahead_m);
    spawn_pedestrians(&mut rng, &mut world);
    world.sort();
    let warm = (WARMUP_S * cfg.log_hz).round() as u64;
    world.t = -(warm as f64) / cfg.log_hz;
    for _ in 0..warm {
        world.step();
    }
    world.t = 0.0;
    let steps = (cfg.scene_s * cfg.log_hz).round() as usize;
    let times = decision_times(cfg);
    let mut at_decision = times
        .iter()
        .map(|t| (t * cfg.log_hz).round() as usize)
        .peekable();
    let (mut ts, mut poses, mut recs) = (Vec::new(), Vec::new(), Vec::new());
    let mut shots: Vec<(usize, Vec<u8>, SceneFacts)> = Vec::new();
    for n in 0..=steps {
        if n > 0 {
            plan.update(&mut rng, &mut world, profile);
            world.step();
            world.t = n as f64 / cfg.log_hz;
        } else {
            plan.update(&mut rng, &mut world, profile);
            world.sort();
        }
        let e = world.ego();
        let (x, y) = world.road.world(e.s, e.d);
        ts.push(world.t);
        poses.push(Pose::new(x, y, world.road.heading(e.s) + e.yaw));
        let lane_change =
            e.lc.map_or(0, |lc| if lc.to_d > lc.from_d { 1 } else { -1 });
        recs.push(EgoRecord {
            t: world.t,
            v: e.v,
            a: e.a,
            lane_change,
            constraint: e.constraint,
        });
        if at_decision.peek() == Some(&n) {
            at_decision.next();
            let img = render(&world, &cfg.raster, &profile.markings);
            let mut facts = scene_facts(&world);
            facts.event = if plan.active(&world) {
                kind
            } else {
                EventKind::None
            };
            shots.push((n, encode_png(&img)?, facts));
        }
    }
    let log = PoseLog::new(ts, poses)?;
    let (t0, grid) = log.resample(cfg.horizons.dt_s)?;
    let windows = sample_decisions(&grid, t0, &cfg.horizons);
    let scene_id = format!("{}-{index:06}", region.as_str());
    if windows.len() != shots.len() {
        return Err(DataError::Config(format!(
            "{scene_id}: {} decision windows but {} rendered decision times (log_hz must put every decision time on a step)",
            windows.len(),
            shots.len()
        )));
    }
    let mut decisions = Vec::with_capacity(windows.len());
    for (k, (win, (n, png, mut facts))) in windows.into_iter().zip(shots).enumerate() {
        if ((win.t_s * cfg.log_hz).round() as usize) != n {
            return Err(DataError::Config(format!(
                "decision {k} of {scene_id}: grid time {} is not step {n}",
                win.t_s
            )));
        }
        facts.maneuver = maneuver(&recs, n, cfg.horizons.future_s());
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
    Ok(SceneOutput {
        decisions,
        collisions: world.collisions.clone(),
        event: kind,
        event_fired: plan.onset.is_some(),
        simulated_s: cfg.scene_s + WARMUP_S,
    })
}
