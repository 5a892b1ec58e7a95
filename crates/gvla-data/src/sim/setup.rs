//! Building a scene: road type, lanes, lights, traffic and the ego, from one scene seed.

use super::agents::{Constraint, Pedestrian, Vehicle};
use super::road::{Crosswalk, Light, Road};
use super::world::{idm, World};
use crate::{RegionProfile, RoadProfile};
use gvla_core::LightState;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Where the ego starts along the road, m (room behind it for followers).
pub(crate) const EGO_START_S: f64 = 220.0;
pub(crate) const ROAD_LENGTH: f64 = 1500.0;

pub(crate) fn road_profile(p: &RegionProfile, urban: bool) -> &RoadProfile {
    if urban {
        &p.urban
    } else {
        &p.highway
    }
}

pub(crate) fn build_road(rng: &mut ChaCha8Rng, p: &RegionProfile, urban: bool) -> Road {
    let rp = road_profile(p, urban);
    let lanes = rng.random_range(rp.lanes_min..=rp.lanes_max);
    let mut road = Road::generate(
        rng,
        ROAD_LENGTH,
        lanes,
        rp.lane_width_m,
        urban,
        rp.speed_limit_mps,
        rp.max_curvature,
    );
    if rp.light_spacing_m > 0.0 {
        let mut s = EGO_START_S + rng.random_range(40.0..1.2 * rp.light_spacing_m);
        while s < ROAD_LENGTH - 100.0 {
            let red = rng.random_bool(rp.red_at_start.clamp(0.0, 1.0));
            road.lights.push(Light {
                s,
                state: if red {
                    LightState::Red
                } else {
                    LightState::Green
                },
                next_change: if red {
                    rng.random_range(2.0..14.0)
                } else {
                    f64::INFINITY
                },
                amber_s: 3.0,
                red_s: 15.0,
            });
            road.crosswalks.push(Crosswalk {
                s: s + 3.5,
                half_len: 2.0,
                signalised: true,
            });
            s += rp.light_spacing_m * rng.random_range(0.7..1.3);
        }
    }
    road
}

pub(crate) struct VehicleSpec {
    pub s: f64,
    pub lane: i32,
    pub v0: f64,
    pub truck: bool,
}

pub(crate) fn make_vehicle(
    road: &Road,
    id: u32,
    spec: &VehicleSpec,
    headway: f64,
    politeness: f64,
) -> Vehicle {
    let (length, width) = if spec.truck { (12.0, 2.5) } else { (4.6, 1.85) };
    Vehicle {
        id,
        s: spec.s,
        d: road.lane_center(spec.lane),
        v: spec.v0,
        a: 0.0,
        length,
        width,
        lane: spec.lane,
        lc: None,
        idm: idm(spec.v0, headway, spec.truck),
        politeness,
        truck: spec.truck,
        ego: false,
        last_lc: -10.0,
        light_decision: None,
        forced_brake: None,
        lat_v: 0.0,
        yaw: 0.0,
        constraint: Constraint::Free,
        cutting_in: false,
    }
}

/// Fills every lane with traffic at the profile's density; speeds start at the IDM
/// equilibrium for each gap so the scene does not begin with a shock wave.
pub(crate) fn spawn_traffic(rng: &mut ChaCha8Rng, road: &Road, p: &RegionProfile) -> Vec<Vehicle> {
    let rp = road_profile(p, road.urban);
    let factor = Normal::new(rp.speed_factor_mean, rp.speed_factor_std.max(1e-6)).ok();
    let mean_gap = 1000.0 / rp.density_per_km_lane.max(0.1);
    let mut out = Vec::new();
    let mut id = 1;
    for lane in 0..road.lanes as i32 {
        let mut s = rng.random_range(5.0..mean_gap);
        while s < ROAD_LENGTH - 60.0 {
            let f = factor.map_or(1.0, |n| n.sample(rng)).clamp(0.6, 1.5);
            // Faster traffic keeps left; trucks keep right.
            let lane_boost = 1.0 + 0.04 * lane as f64;
            let truck = lane == 0 && rng.random_bool(p.truck_fraction.clamp(0.0, 1.0));
            let spec = VehicleSpec {
                s,
                lane,
                v0: rp.speed_limit_mps * f * lane_boost,
                truck,
            };
            let headway = p.time_headway_s * rng.random_range(0.8..1.25);
            let v = make_vehicle(road, id, &spec, headway, p.politeness);
            out.push(v);
            id += 1;
            let gap = rng.random_range(0.0..1.0f64);
            s += 8.0
                + spec.v0 * 0.8
                + (-gap.max(1e-9).ln()) * mean_gap * 0.8
                + if truck { 8.0 } else { 0.0 };
        }
    }
    // Speed = min(v0, equilibrium for the gap to the leader in the same lane).
    let mut by_lane: Vec<usize> = (0..out.len()).collect();
    by_lane.sort_by(|&a, &b| {
        out[a]
            .lane
            .cmp(&out[b].lane)
            .then(out[a].s.total_cmp(&out[b].s))
    });
    for w in by_lane.windows(2) {
        let (f, l) = (w[0], w[1]);
        if out[f].lane == out[l].lane {
            let gap = out[l].rear() - out[f].front();
            let eq = ((gap - out[f].idm.s0) / out[f].idm.t).max(0.0);
            out[f].v = out[f].v.min(eq);
        }
    }
    out
}

/// The expert: obeys the limit, keeps 1.5 s, brakes comfortably, is fairly polite.
pub(crate) fn make_ego(road: &Road, lane: i32, v: f64) -> Vehicle {
    let spec = VehicleSpec {
        s: EGO_START_S,
        lane,
        v0: road.speed_limit,
        truck: false,
    };
    let mut ego = make_vehicle(road, 0, &spec, 1.5, 0.5);
    ego.ego = true;
    ego.v = v;
    ego.idm.s0 = 3.0;
    ego.idm.a = 1.5;
    ego.idm.b = 2.0;
    ego
}

/// Puts the ego into the traffic: clears room around it and starts it at a speed its leader
/// allows.
pub(crate) fn insert_ego(world: &mut World, lane: i32) {
    let lw = world.road.lane_width;
    let c = world.road.lane_center(lane);
    let room = (EGO_START_S - 25.0, EGO_START_S + 25.0);
    world
        .vehicles
        .retain(|v| v.ego || !(overlap_lane(v, c, lw) && v.s > room.0 && v.s < room.1));
    let lead_gap = world
        .vehicles
        .iter()
        .filter(|v| overlap_lane(v, c, lw) && v.s > EGO_START_S)
        .map(|v| v.rear() - EGO_START_S - 2.3)
        .fold(f64::INFINITY, f64::min);
    let v = world
        .road
        .speed_limit
        .min(((lead_gap - 3.0) / 1.5).max(0.0));
    let ego = make_ego(&world.road, lane, v);
    world.vehicles.insert(0, ego);
    settle_speeds(&mut world.vehicles, lw);
}

/// Caps every vehicle's speed, front to back per lane, at what its gap allows: the IDM
/// equilibrium and a closing speed it can shed at 2 m/s². Without it, fast followers would
/// start right behind a slower ego.
fn settle_speeds(vs: &mut [Vehicle], lw: f64) {
    let mut order: Vec<usize> = (0..vs.len()).collect();
    order.sort_by(|&a, &b| vs[b].s.total_cmp(&vs[a].s));
    for (k, &f) in order.iter().enumerate() {
        let band = vs[f].band(lw);
        let lead = order[..k]
            .iter()
            .rev()
            .copied()
            .find(|&l| super::world::overlaps(band, vs[l].band(lw)));
        if let Some(l) = lead {
            let gap = (vs[l].rear() - vs[f].front() - vs[f].idm.s0).max(0.0);
            let eq = gap / vs[f].idm.t;
            let closing = vs[l].v + (2.0 * 2.0 * gap).sqrt();
            vs[f].v = vs[f].v.min(eq).min(closing);
        }
    }
}

fn overlap_lane(v: &Vehicle, c: f64, lw: f64) -> bool {
    (v.d - c).abs() < lw / 2.0
}

/// Town pedestrians: strollers on both sidewalks, and people crossing at signalised
/// crosswalks while the vehicles have red (they finish before it turns green).
pub(crate) fn spawn_pedestrians(rng: &mut ChaCha8Rng, world: &mut World) {
    if !world.road.urban {
        return;
    }
    let w = world.road.width();
    let n = rng.random_range(3..10);
    for _ in 0..n {
        let right = rng.random_bool(0.5);
        let dir = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        world.peds.push(Pedestrian {
            s: EGO_START_S + rng.random_range(-10.0..350.0),
            d: if right {
                -rng.random_range(1.8..3.2)
            } else {
                w + rng.random_range(1.8..3.2)
            },
            vd: 0.0,
            vs: dir * rng.random_range(0.9..1.6),
            crossing: false,
            step_out: None,
            walk_speed: 1.3,
            target_d: 0.0,
        });
    }
    let lights: Vec<(f64, f64)> = world
        .road
        .lights
        .iter()
        .filter(|l| l.state == LightState::Red && l.next_change.is_finite())
        .map(|l| (l.s, l.next_change))
        .collect();
    for (s, green_at) in lights {
        let walk_speed = rng.random_range(1.3..1.7);
        let crossing_s = (w + 3.2) / walk_speed + 1.0;
        if green_at < crossing_s || !rng.random_bool(0.7) {
            continue;
        }
        let right = rng.random_bool(0.5);
        let (d, target_d) = if right {
            (-1.6, w + 1.6)
        } else {
            (w + 1.6, -1.6)
        };
        world.peds.push(Pedestrian {
            s: s + 3.5 + rng.random_range(-1.2..1.2),
            d,
            vd: 0.0,
            vs: 0.0,
            crossing: true,
            step_out: Some(rng.random_range(0.0..(green_at - crossing_s).max(0.01))),
            walk_speed,
            target_d,
        });
    }
}
