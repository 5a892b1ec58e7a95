//! Closed-loop hooks: a scene stepped one tick at a time, with the ego driven either by the
//! expert (as in [`super::simulate_scene`]) or by an external controller's
//! [`EgoCommand`]. Everything else — traffic (IDM/MOBIL), lights, pedestrians and the
//! scene's long-tail event — reacts to the ego as in the generator, and the scene is set up
//! from the same RNG stream, so scene `index` under `seed` is the scene of open loop.
//!
//! The driver is the only public handle on the generator's world; it exposes what a
//! closed-loop evaluation must read (the ego's pose and speed, the front-view image, the
//! collisions, time to collision ahead, how far the ego is off the carriageway) and no more.

use super::agents::{Constraint, Vehicle, MAX_DECEL, PED_RADIUS};
use super::events::Plan;
use super::render::render;
use super::road::Road;
use super::scene::{ego_pose, set_up, warm_up};
use super::world::{corners, overlaps, World};
use crate::{DataError, Region, RegionProfile, SimConfig};
use gvla_core::{EventKind, Pose};
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// What an external controller commands for one step: longitudinal acceleration and the
/// curvature of the path the ego drives (1/m, positive to the left). Non-finite values are
/// taken as full braking and straight ahead; the acceleration is clipped to the vehicles'
/// physical limit (±9 m/s²).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoCommand {
    pub accel_mps2: f64,
    pub curvature: f64,
}

/// What the ego touched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContactKind {
    Vehicle,
    Pedestrian,
    /// A static blockage: stalled vehicle, debris or lane closure.
    Obstacle,
}

/// The first contact of the ego with one other party (one per party and scene).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    /// E.g. `vehicle 12`, `pedestrian 0`, `debris 0`.
    pub party: String,
    pub kind: ContactKind,
    /// Scene time of the contact, s.
    pub t: f64,
    pub ego_speed: f64,
    /// The ego's lateral speed relative to the road, m/s (left positive).
    pub ego_lateral_speed: f64,
    pub other_speed: f64,
    /// A vehicle whose centre was behind the ego's (it ran into the ego from behind).
    pub from_behind: bool,
    /// A vehicle that was changing lanes.
    pub other_merging: bool,
}

/// The ego's state after the last step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    /// World pose (the pose logged in open loop).
    pub pose: Pose,
    /// Speed, m/s, and the acceleration of the last step, m/s².
    pub v: f64,
    pub a: f64,
    /// Frenet position along the road and left of its right edge, m.
    pub s: f64,
    pub d: f64,
}

/// One scene, stepped by the caller (see the module docs).
pub struct SceneDriver {
    profile: RegionProfile,
    cfg: SimConfig,
    rng: ChaCha8Rng,
    world: World,
    plan: Plan,
    step: usize,
}

impl SceneDriver {
    /// Scene `index` of `region` under `seed`, set up and warmed up exactly as
    /// [`super::simulate_scene`] does, at scene time 0 (step 0 done).
    pub fn new(
        cfg: &SimConfig,
        region: Region,
        index: usize,
        seed: u64,
    ) -> Result<Self, DataError> {
        cfg.validate()?;
        let profile = cfg.profile(region).into_owned();
        let mut rng = ChaCha8Rng::seed_from_u64(super::scene_seed(seed, region, index));
        let (mut world, mut plan) = set_up(cfg, &profile, &mut rng);
        warm_up(cfg, &mut world);
        // Step 0 of the generator's loop: the event may fire, nothing moves.
        plan.update(&mut rng, &mut world, &profile);
        world.sort();
        Ok(Self {
            profile,
            cfg: cfg.clone(),
            rng,
            world,
            plan,
            step: 0,
        })
    }

    /// Advances one step of 1 / `log_hz` s: the ego follows `command`, or the expert where
    /// it is `None`.
    pub fn step(&mut self, command: Option<EgoCommand>) {
        self.world.ego_command = command;
        self.plan
            .update(&mut self.rng, &mut self.world, &self.profile);
        self.world.step();
        self.step += 1;
        // As the generator does: time from the step count, free of summed rounding.
        self.world.t = self.step as f64 / self.cfg.log_hz;
    }

    /// Scene time, s.
    pub fn t(&self) -> f64 {
        self.world.t
    }

    pub fn step_index(&self) -> usize {
        self.step
    }

    /// Integration step, s.
    pub fn dt(&self) -> f64 {
        self.world.dt
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    pub fn ego(&self) -> EgoState {
        let e = self.world.ego();
        EgoState {
            pose: ego_pose(&self.world),
            v: e.v,
            a: e.a,
            s: e.s,
            d: e.d,
        }
    }

    /// The front-view image o_t of the current state (the open-loop decision image).
    pub fn render(&self) -> RgbImage {
        render(&self.world, &self.cfg.raster, &self.profile.markings)
    }

    /// The ego's collisions so far, one per other party.
    pub fn contacts(&self) -> &[Contact] {
        &self.world.contacts
    }

    /// The scene's long-tail event (drawn; it may not have fired) and whether it fired.
    pub fn event(&self) -> (EventKind, bool) {
        (self.plan.kind, self.plan.onset.is_some())
    }

    /// Time to collision with the nearest vehicle, obstacle or pedestrian ahead in the
    /// ego's lane band, at constant speeds (`None`: nothing ahead is being closed on).
    pub fn time_to_collision(&self) -> Option<f64> {
        let w = &self.world;
        let ego = w.ego();
        let band = ego.band(w.road.lane_width);
        let mut best: Option<f64> = None;
        let mut take = |gap: f64, closing: f64| {
            if closing > 0.0 {
                let t = gap.max(0.0) / closing;
                best = Some(best.map_or(t, |b: f64| b.min(t)));
            }
        };
        if let Some((j, gap)) = w.leader_in(0, band) {
            take(gap, ego.v - w.vehicles[j].v);
        }
        for o in &w.obstacles {
            if overlaps(band, (o.d0, o.d1)) && o.s1 > ego.front() {
                take(o.s0 - ego.front(), ego.v);
            }
        }
        for p in &w.peds {
            let inside = p.d > band.0 - PED_RADIUS && p.d < band.1 + PED_RADIUS;
            if inside && p.s > ego.front() - 0.5 {
                take(p.s - PED_RADIUS - ego.front(), ego.v);
            }
        }
        best
    }

    /// How far the ego's footprint reaches beyond the carriageway (its lanes, and the
    /// on-ramp where there is one), m; 0 when it is inside.
    pub fn off_road_m(&self) -> f64 {
        let w = &self.world;
        let e = w.ego();
        let box_ = corners(e.s, e.d, e.length, e.width, e.yaw);
        let lo = if w.road.ramp_at(e.s) {
            -w.road.lane_width
        } else {
            0.0
        };
        let hi = w.road.width();
        box_.iter()
            .map(|&(_, d)| (lo - d).max(d - hi))
            .fold(0.0, f64::max)
    }

    /// The region's driving profile (for reports).
    pub fn profile(&self) -> &RegionProfile {
        &self.profile
    }

    /// The world, read-only, for the snapshot module.
    pub(super) fn world(&self) -> &World {
        &self.world
    }
}

/// One step of an externally driven ego: the kinematic unicycle in the road's Frenet frame
/// (path curvature and acceleration commanded), so the ego may leave its lane centre, yaw
/// freely and stop anywhere. Lane-change state is dropped: the controller owns the lateral
/// motion, and `lane` is the lane the ego's centre is in (what other drivers see).
pub(crate) fn integrate_external(v: &mut Vehicle, road: &Road, cmd: EgoCommand, dt: f64) {
    let a = if cmd.accel_mps2.is_finite() {
        cmd.accel_mps2
    } else {
        -MAX_DECEL
    };
    let a = a.clamp(-MAX_DECEL, MAX_DECEL);
    let kappa = if cmd.curvature.is_finite() {
        cmd.curvature
    } else {
        0.0
    };
    let v_new = (v.v + a * dt).max(0.0);
    let vm = 0.5 * (v.v + v_new);
    let kr = road.curvature(v.s);
    // Frenet kinematics for the position; the world heading integrates the commanded
    // curvature exactly and the yaw is re-read against the road's heading at the new s
    // (the logged heading is road heading + yaw, so it turns by exactly v·κ·dt).
    let heading = road.heading(v.s) + v.yaw;
    let s_dot = vm * v.yaw.cos() / (1.0 - kr * v.d).max(0.1);
    let d_dot = vm * v.yaw.sin();
    v.s += s_dot * dt;
    v.d += d_dot * dt;
    v.yaw = heading + vm * kappa * dt - road.heading(v.s);
    v.v = v_new;
    // Standing still, the brakes hold the car: no acceleration is realised.
    v.a = if v_new == 0.0 && a < 0.0 { 0.0 } else { a };
    v.lat_v = d_dot;
    v.lc = None;
    v.cutting_in = false;
    v.forced_brake = None;
    v.constraint = Constraint::Free;
    v.lane = road.lane_at(v.s, v.d);
}
