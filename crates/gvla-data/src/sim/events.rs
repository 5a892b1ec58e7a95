//! Long-tail events: chosen per scene from the region's mix, set up at the start and fired
//! when the ego reaches the situation they need (so the expert can still react lawfully).

use super::agents::{Obstacle, ObstacleKind, Pedestrian, Vehicle};
use super::mobil::start_lane_change;
use super::road::{Crosswalk, Light, Ramp};
use super::setup::{make_vehicle, VehicleSpec};
use super::world::World;
use crate::{EventMix, RegionProfile};
use gvla_core::{EventKind, LightState};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Draws the scene's event; kinds the road type cannot host fall back to none.
pub(crate) fn draw_event(rng: &mut ChaCha8Rng, mix: &EventMix, urban: bool) -> EventKind {
    let table = [
        (
            EventKind::LeadEmergencyBrake,
            mix.lead_emergency_brake,
            true,
        ),
        (EventKind::CutIn, mix.cut_in, true),
        (EventKind::StalledVehicle, mix.stalled_vehicle, true),
        (EventKind::Debris, mix.debris, true),
        (
            EventKind::PedestrianCrossing,
            mix.pedestrian_crossing,
            urban,
        ),
        (EventKind::LightAmberRed, mix.light_amber_red, urban),
        (EventKind::LaneClosureMerge, mix.lane_closure_merge, true),
        (EventKind::OnRampMerge, mix.on_ramp_merge, !urban),
    ];
    let u: f64 = rng.random_range(0.0..1.0);
    let mut acc = 0.0;
    for (kind, p, feasible) in table {
        acc += p.max(0.0);
        if u < acc {
            return if feasible { kind } else { EventKind::None };
        }
    }
    EventKind::None
}

/// The event's state within one scene.
#[derive(Debug, Clone)]
pub(crate) struct Plan {
    pub kind: EventKind,
    /// Scene time it fired (or became visible, for static ones).
    pub onset: Option<f64>,
    /// Earliest scene time at which it may fire.
    earliest: f64,
    /// Vehicle id (lead brake, cut-in), light / crosswalk / obstacle index.
    target: Option<u32>,
    index: usize,
    ramp_spawned: bool,
    view_ahead: f64,
}

impl Plan {
    pub fn setup(
        rng: &mut ChaCha8Rng,
        world: &mut World,
        kind: EventKind,
        p: &RegionProfile,
        view_ahead: f64,
    ) -> Self {
        let mut plan = Plan {
            kind,
            onset: None,
            earliest: rng.random_range(2.5..9.0),
            target: None,
            index: 0,
            ramp_spawned: false,
            view_ahead,
        };
        let ego = world.ego().clone();
        // How far ahead the situation should be: reached around t = 6..12 s.
        let ahead = ego.v.max(8.0) * rng.random_range(6.0..11.0);
        // Each helper draws from `rng` in the order the scene's bytes depend on.
        match kind {
            EventKind::StalledVehicle | EventKind::Debris | EventKind::LaneClosureMerge => {
                let s0 = ego.s + ahead.max(view_ahead + 20.0);
                plan.index = setup_blockage(rng, world, kind, &ego, s0);
            }
            EventKind::PedestrianCrossing => {
                plan.index = setup_crossing(rng, world, ego.s + ahead.max(view_ahead + 10.0));
            }
            EventKind::LightAmberRed => {
                plan.index = setup_light(world, ego.s + ahead.max(view_ahead + 10.0));
            }
            EventKind::CutIn => setup_cut_in(rng, world, &mut plan, p),
            EventKind::OnRampMerge => {
                let s_start = ego.s + ahead.max(view_ahead + 20.0);
                world.road.ramp = Some(Ramp {
                    s_start,
                    s_end: s_start + rng.random_range(160.0..220.0),
                });
            }
            EventKind::LeadEmergencyBrake => setup_lead(rng, world, p),
            EventKind::None => {}
        }
        plan
    }

    /// Fires the event when its situation is reached.
    pub fn update(&mut self, rng: &mut ChaCha8Rng, world: &mut World, p: &RegionProfile) {
        if world.t < 0.0 {
            return;
        }
        match self.kind {
            EventKind::StalledVehicle | EventKind::Debris | EventKind::LaneClosureMerge => {
                let o = &world.obstacles[self.index];
                if self.onset.is_none() && o.s0 - world.ego().s <= self.view_ahead {
                    self.onset = Some(world.t);
                }
            }
            EventKind::LeadEmergencyBrake => self.fire_lead_brake(rng, world),
            EventKind::CutIn => self.fire_cut_in(rng, world),
            EventKind::PedestrianCrossing => self.fire_pedestrian(world),
            EventKind::LightAmberRed => self.fire_light(world),
            EventKind::OnRampMerge => self.spawn_ramp(rng, world, p),
            EventKind::None => {}
        }
    }

    /// Whether the event shapes the decision at the current time (tag for the facts).
    pub fn active(&self, world: &World) -> bool {
        let Some(on) = self.onset else { return false };
        let ego = world.ego();
        match self.kind {
            EventKind::LeadEmergencyBrake | EventKind::CutIn => world.t - on <= 5.0,
            EventKind::StalledVehicle | EventKind::Debris | EventKind::LaneClosureMerge => {
                world.obstacles[self.index].s1 > ego.rear()
            }
            EventKind::PedestrianCrossing => world.peds[self.index].crossing || world.t - on <= 2.0,
            EventKind::LightAmberRed => {
                let l = &world.road.lights[self.index];
                l.state != LightState::Green && l.s > ego.front() - 1.0
            }
            EventKind::OnRampMerge => world.road.ramp.is_some_and(|r| ego.rear() < r.s_end),
            EventKind::None => false,
        }
    }

    fn fire_lead_brake(&mut self, rng: &mut ChaCha8Rng, world: &mut World) {
        if self.onset.is_some() || world.t < self.earliest {
            return;
        }
        let lw = world.road.lane_width;
        let ego = world.ego();
        let Some((j, gap)) = world.leader_in(0, ego.band(lw)) else {
            return;
        };
        let lead = &world.vehicles[j];
        if ego.lc.is_some()
            || lead.lc.is_some()
            || lead.v < 6.0
            || gap < 6.0 + 0.8 * ego.v
            || gap > 60.0
        {
            return;
        }
        let dec = rng.random_range(5.5..8.0);
        let floor = lead.v * rng.random_range(0.0..0.4);
        world.vehicles[j].forced_brake = Some((dec, floor));
        self.target = Some(world.vehicles[j].id);
        self.onset = Some(world.t);
    }

    fn fire_cut_in(&mut self, rng: &mut ChaCha8Rng, world: &mut World) {
        if self.onset.is_some() || world.t < self.earliest.min(4.0) {
            return;
        }
        let Some(id) = self.target else { return };
        let Some(j) = world.vehicles.iter().position(|v| v.id == id) else {
            return;
        };
        let (ego, c) = (world.ego(), &world.vehicles[j]);
        let gap = c.rear() - ego.front();
        let dv = ego.v - c.v;
        let need = if dv > 0.0 {
            dv * dv / (2.0 * (gap - 3.0).max(0.1))
        } else {
            0.0
        };
        if ego.lc.is_some()
            || c.lc.is_some()
            || (c.lane - ego.lane).abs() != 1
            || !(5.0..25.0).contains(&gap)
            || need > 4.0
        {
            return;
        }
        // The target lane must be free beside the cutter (other than the ego behind it).
        let lw = world.road.lane_width;
        let band = (
            world.road.lane_center(ego.lane) - 1.0,
            world.road.lane_center(ego.lane) + 1.0,
        );
        let blocked = world.vehicles.iter().enumerate().any(|(k, v)| {
            k != j
                && k != 0
                && super::world::overlaps(band, v.band(lw))
                && v.front() > c.rear() - 4.0
                && v.rear() < c.front() + 4.0
        });
        if blocked {
            return;
        }
        let lane = ego.lane;
        world.vehicles[j].cutting_in = true;
        let saved = world.lane_change_s;
        world.lane_change_s = rng.random_range(1.8..2.8);
        start_lane_change(world, j, lane);
        world.lane_change_s = saved;
        self.onset = Some(world.t);
    }

    fn fire_pedestrian(&mut self, world: &mut World) {
        if self.onset.is_some() {
            return;
        }
        let c_s = world.peds[self.index].s;
        let stop = c_s - 3.0;
        let ego = world.ego();
        let gap = stop - ego.front();
        // Steps out while the ego is 3–5 s away and every approaching vehicle can stop gently.
        if gap < 15.0 || gap > ego.v.max(5.0) * 5.0 || gap < ego.v * 3.0 {
            return;
        }
        let all_can_stop = world.vehicles.iter().all(|v| {
            let g = stop - v.front();
            !(-6.0..=120.0).contains(&g) || v.v * v.v / (2.0 * g.max(0.1)) <= 4.0
        });
        if all_can_stop {
            let t = world.t;
            let p = &mut world.peds[self.index];
            p.crossing = true;
            p.step_out = Some(t + 0.8);
            self.onset = Some(t);
        }
    }

    fn fire_light(&mut self, world: &mut World) {
        if self.onset.is_some() {
            return;
        }
        let l = &world.road.lights[self.index];
        let ego = world.ego();
        let gap = l.s - ego.front();
        if ego.v > 3.0 && gap > 0.0 && gap / ego.v <= 4.2 && gap / ego.v >= 2.4 {
            let t = world.t;
            let l = &mut world.road.lights[self.index];
            l.state = LightState::Amber;
            l.next_change = t + l.amber_s;
            self.onset = Some(t);
        }
    }

    fn spawn_ramp(&mut self, rng: &mut ChaCha8Rng, world: &mut World, p: &RegionProfile) {
        let Some(r) = world.road.ramp else { return };
        if self.ramp_spawned || r.s_start - world.ego().s > 75.0 {
            return;
        }
        self.ramp_spawned = true;
        let n = rng.random_range(1..=2);
        let v = world.ego().v * rng.random_range(0.7..0.9);
        let next_id = world.vehicles.iter().map(|v| v.id).max().unwrap_or(0) + 1;
        for k in 0..n {
            let spec = VehicleSpec {
                s: r.s_start + 4.0 + 14.0 * (n - 1 - k) as f64,
                lane: -1,
                v0: world.road.speed_limit * 0.95,
                truck: false,
            };
            let mut veh = make_vehicle(
                &world.road,
                next_id + k as u32,
                &spec,
                p.time_headway_s,
                p.politeness,
            );
            veh.v = v;
            world.vehicles.push(veh);
        }
        self.onset = Some(world.t);
    }
}

/// A stalled vehicle, debris or a lane closure in the ego lane from `s0` on, with no traffic
/// inside or just before it at the start; returns the obstacle's index.
fn setup_blockage(
    rng: &mut ChaCha8Rng,
    world: &mut World,
    kind: EventKind,
    ego: &Vehicle,
    s0: f64,
) -> usize {
    let lw = world.road.lane_width;
    let (okind, len, d0, d1) = match kind {
        EventKind::StalledVehicle => {
            let c = world.road.lane_center(ego.lane) + rng.random_range(-0.3..0.3);
            (ObstacleKind::StalledVehicle, 4.6, c - 0.93, c + 0.93)
        }
        EventKind::Debris => {
            let c = world.road.lane_center(ego.lane) + rng.random_range(-0.4..0.4);
            let half = rng.random_range(0.6..1.1);
            (
                ObstacleKind::Debris,
                rng.random_range(1.2..3.0),
                c - half,
                c + half,
            )
        }
        _ => (
            ObstacleKind::LaneClosure,
            rng.random_range(150.0..260.0),
            ego.lane as f64 * lw + 0.15,
            (ego.lane + 1) as f64 * lw - 0.15,
        ),
    };
    world.obstacles.push(Obstacle {
        kind: okind,
        s0,
        s1: s0 + len,
        d0,
        d1,
        lane: ego.lane,
    });
    // No traffic inside or just before the blockage at the start.
    world
        .vehicles
        .retain(|v| v.ego || !(v.lane == ego.lane && v.front() > s0 - 40.0 && v.rear() < s0 + len));
    world.obstacles.len() - 1
}

/// An unsignalised crosswalk at `s` (clear of other lights and crosswalks) and a pedestrian
/// waiting on one side of it; returns the pedestrian's index.
fn setup_crossing(rng: &mut ChaCha8Rng, world: &mut World, s: f64) -> usize {
    world.road.lights.retain(|l| (l.s - s).abs() > 50.0);
    world.road.crosswalks.retain(|c| (c.s - s).abs() > 50.0);
    world.road.crosswalks.push(Crosswalk {
        s,
        half_len: 2.0,
        signalised: false,
    });
    let right = rng.random_bool(0.5);
    let w = world.road.width();
    let (d, target) = if right {
        (-1.6, w + 1.6)
    } else {
        (w + 1.6, -1.6)
    };
    let walk_speed = rng.random_range(1.2..1.7);
    world.peds.push(Pedestrian {
        s: s + rng.random_range(-1.0..1.0),
        d,
        vd: 0.0,
        vs: 0.0,
        crossing: false,
        step_out: None,
        walk_speed,
        target_d: target,
    });
    world.peds.len() - 1
}

/// A green light at `s` (clear of other lights and crosswalks) with its signalised
/// crosswalk just after; returns the light's index.
fn setup_light(world: &mut World, s: f64) -> usize {
    world.road.lights.retain(|l| (l.s - s).abs() > 60.0);
    world.road.crosswalks.retain(|c| (c.s - s).abs() > 60.0);
    world.road.lights.push(Light {
        s,
        state: LightState::Green,
        next_change: f64::INFINITY,
        amber_s: 3.0,
        red_s: 15.0,
    });
    world.road.crosswalks.push(Crosswalk {
        s: s + 3.5,
        half_len: 2.0,
        signalised: true,
    });
    world.road.lights.len() - 1
}

fn setup_cut_in(rng: &mut ChaCha8Rng, world: &mut World, plan: &mut Plan, p: &RegionProfile) {
    let ego = world.ego().clone();
    let lanes = world.road.lanes as i32;
    let side = if ego.lane == 0 {
        1
    } else if ego.lane == lanes - 1 {
        -1
    } else if rng.random_bool(0.5) {
        1
    } else {
        -1
    };
    let lane = ego.lane + side;
    let s = ego.s + rng.random_range(30.0..55.0);
    let v0 = (ego.v - rng.random_range(3.0..6.0)).max(4.0);
    let c = world.road.lane_center(lane);
    world
        .vehicles
        .retain(|v| v.ego || !((v.d - c).abs() < 2.0 && (v.s - s).abs() < 35.0));
    let id = world.vehicles.iter().map(|v| v.id).max().unwrap_or(0) + 1;
    let spec = VehicleSpec {
        s,
        lane,
        v0,
        truck: false,
    };
    let mut veh = make_vehicle(&world.road, id, &spec, p.time_headway_s, 0.0);
    veh.v = v0;
    // It stays in its lane until the cut-in fires.
    veh.last_lc = f64::INFINITY;
    world.vehicles.push(veh);
    plan.target = Some(id);
}

/// A leader in the ego lane at a comfortable following distance, a little slower than the
/// ego wants to go, so there is someone to brake when the event fires.
fn setup_lead(rng: &mut ChaCha8Rng, world: &mut World, p: &RegionProfile) {
    let ego = world.ego().clone();
    let gap = (1.6 * ego.v).max(20.0) + rng.random_range(0.0..10.0);
    let s = ego.front() + gap + 2.3;
    let c = world.road.lane_center(ego.lane);
    world
        .vehicles
        .retain(|v| v.ego || !((v.d - c).abs() < 2.0 && v.s > ego.s && v.s < s + 30.0));
    let id = world.vehicles.iter().map(|v| v.id).max().unwrap_or(0) + 1;
    let v0 = ego.idm.v0 * rng.random_range(0.85..0.97);
    let spec = VehicleSpec {
        s,
        lane: ego.lane,
        v0,
        truck: false,
    };
    let mut veh = make_vehicle(&world.road, id, &spec, p.time_headway_s, p.politeness);
    veh.v = ego.v.min(v0);
    veh.last_lc = f64::INFINITY;
    world.vehicles.push(veh);
}
