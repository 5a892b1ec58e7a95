//! The traffic world and its time step: IDM longitudinal control against vehicles, obstacles,
//! lights, crosswalks and pedestrians; lane-change progress; expert collision counting.
//! An external controller may drive the ego instead of the expert (closed loop): see
//! [`World::ego_command`] and `drive.rs`.

use super::agents::{
    smoothstep, Constraint, Idm, Obstacle, Pedestrian, Vehicle, MAX_DECEL, MAX_LC_YAW, PED_RADIUS,
};
use super::drive::{integrate_external, Contact, ContactKind, EgoCommand};
use super::road::Road;
use gvla_core::LightState;

/// Lateral acceleration the drivers accept in bends, m/s².
const LAT_ACC: f64 = 2.0;
/// How far vehicles look for leaders, m.
const LOOK_AHEAD: f64 = 160.0;

#[derive(Debug, Clone)]
pub(crate) struct World {
    pub t: f64,
    pub dt: f64,
    pub step: u64,
    pub road: Road,
    /// Index 0 is the ego (the expert).
    pub vehicles: Vec<Vehicle>,
    pub obstacles: Vec<Obstacle>,
    pub peds: Vec<Pedestrian>,
    pub lane_change_s: f64,
    pub keep_right_bias: f64,
    /// Amber: stop if it needs at most this deceleration, m/s².
    pub amber_stop_decel: f64,
    /// Expert collisions so far (distinct other parties).
    pub collisions: Vec<String>,
    /// The same collisions, structured (one per entry of `collisions`, same order).
    pub contacts: Vec<Contact>,
    /// `Some`: an external controller drives the ego this step instead of the expert's
    /// IDM/MOBIL (closed loop); `None`: the expert drives.
    pub ego_command: Option<EgoCommand>,
    /// `order[k]` = index of the k-th vehicle by increasing s.
    order: Vec<usize>,
    pos: Vec<usize>,
}

pub(crate) fn overlaps(a: (f64, f64), b: (f64, f64)) -> bool {
    a.0 < b.1 - 0.1 && b.0 < a.1 - 0.1
}

impl World {
    pub fn new(road: Road, dt: f64, vehicles: Vec<Vehicle>) -> Self {
        Self {
            t: 0.0,
            dt,
            step: 0,
            road,
            vehicles,
            obstacles: Vec::new(),
            peds: Vec::new(),
            lane_change_s: 4.0,
            keep_right_bias: 0.0,
            amber_stop_decel: 3.5,
            collisions: Vec::new(),
            contacts: Vec::new(),
            ego_command: None,
            order: Vec::new(),
            pos: Vec::new(),
        }
    }

    pub fn ego(&self) -> &Vehicle {
        &self.vehicles[0]
    }

    pub fn sort(&mut self) {
        let mut order: Vec<usize> = (0..self.vehicles.len()).collect();
        order.sort_by(|&a, &b| {
            self.vehicles[a]
                .s
                .total_cmp(&self.vehicles[b].s)
                .then(self.vehicles[a].id.cmp(&self.vehicles[b].id))
        });
        let mut pos = vec![0; order.len()];
        for (k, &i) in order.iter().enumerate() {
            pos[i] = k;
        }
        self.order = order;
        self.pos = pos;
    }

    /// Nearest vehicle ahead of `i` whose band overlaps `band`: (index, bumper gap).
    pub fn leader_in(&self, i: usize, band: (f64, f64)) -> Option<(usize, f64)> {
        let me = &self.vehicles[i];
        let lw = self.road.lane_width;
        for &j in &self.order[self.pos[i] + 1..] {
            let o = &self.vehicles[j];
            if o.s - me.s > LOOK_AHEAD {
                break;
            }
            if overlaps(band, o.band(lw)) {
                return Some((j, o.rear() - me.front()));
            }
        }
        None
    }

    /// Nearest vehicle behind `i` whose band overlaps `band`: (index, bumper gap).
    pub fn follower_in(&self, i: usize, band: (f64, f64)) -> Option<(usize, f64)> {
        let me = &self.vehicles[i];
        let lw = self.road.lane_width;
        for &j in self.order[..self.pos[i]].iter().rev() {
            let o = &self.vehicles[j];
            if me.s - o.s > LOOK_AHEAD {
                break;
            }
            if overlaps(band, o.band(lw)) {
                return Some((j, me.rear() - o.front()));
            }
        }
        None
    }

    /// Desired speed of `i`, capped by the bends within the next 60 m.
    pub fn desired_speed(&self, i: usize) -> f64 {
        let v = &self.vehicles[i];
        let k = (0..4)
            .map(|m| self.road.curvature(v.s + 20.0 * m as f64).abs())
            .fold(0.0, f64::max);
        v.idm.v0.min((LAT_ACC / k.max(1e-6)).sqrt())
    }

    /// IDM acceleration of `i` with its lane band `band` (current or hypothetical), and
    /// what limits it.
    pub fn accel_in(&self, i: usize, band: (f64, f64)) -> (f64, Constraint) {
        let me = &self.vehicles[i];
        let v0 = self.desired_speed(i);
        let idm = me.idm;
        let mut best = (idm.accel(me.v, v0, None), Constraint::Free);
        let mut take = |a: f64, c: Constraint| {
            if a < best.0 {
                best = (a, c);
            }
        };
        if let Some((j, gap)) = self.leader_in(i, band) {
            let o = &self.vehicles[j];
            let kind = if o.cutting_in || (o.lc.is_some() && o.lane == me.lane) {
                Constraint::Merger
            } else {
                Constraint::Vehicle
            };
            take(idm.accel(me.v, v0, Some((gap, o.v))), kind);
        }
        for o in &self.obstacles {
            if overlaps(band, (o.d0, o.d1)) && o.s1 > me.front() && o.s0 - me.front() < LOOK_AHEAD {
                take(
                    idm.accel(me.v, v0, Some((o.s0 - me.front(), 0.0))),
                    Constraint::Obstacle,
                );
            }
        }
        if let Some(r) = self.road.ramp {
            if band.0 < 0.0 && me.front() < r.s_end {
                take(
                    idm.accel(me.v, v0, Some((r.s_end - me.front(), 0.0))),
                    Constraint::RampEnd,
                );
            }
        }
        for p in &self.peds {
            let on_road = p.d > -0.5 && p.d < self.road.width() + 0.5;
            if on_road && p.d > band.0 - 0.8 && p.d < band.1 + 0.8 && p.s > me.front() - 0.5 {
                let gap = p.s - PED_RADIUS - me.front() - 1.5;
                take(
                    idm.accel(me.v, v0, Some((gap, 0.0))),
                    Constraint::Pedestrian,
                );
            }
        }
        if let Some(a) = self.stop_line_accel(i, v0) {
            take(a.0, a.1);
        }

        if let Some((dec, _)) = me.forced_brake {
            best.0 = best.0.min(-dec);
        }
        best
    }

    /// Stopping for a red/amber light or for a pedestrian on a crosswalk ahead.
    fn stop_line_accel(&self, i: usize, v0: f64) -> Option<(f64, Constraint)> {
        let me = &self.vehicles[i];
        let mut out: Option<(f64, Constraint)> = None;
        for (k, l) in self.road.lights.iter().enumerate() {
            let gap = l.s - me.front();
            if !(-0.5..=LOOK_AHEAD).contains(&gap) || l.state == LightState::Green {
                continue;
            }
            let goes = matches!(me.light_decision, Some((lk, true)) if lk == k);
            if !goes {
                let a = me.idm.accel(me.v, v0, Some((gap + me.idm.s0 - 0.5, 0.0)));
                out = Some(out.map_or((a, Constraint::Light), |o| {
                    if a < o.0 {
                        (a, Constraint::Light)
                    } else {
                        o
                    }
                }));
            }
        }
        for c in &self.road.crosswalks {
            let stop = c.s - c.half_len - 1.0;
            let gap = stop - me.front();
            if !(-0.5..=LOOK_AHEAD).contains(&gap) {
                continue;
            }
            let busy = self.peds.iter().any(|p| {
                p.crossing
                    && (p.s - c.s).abs() <= c.half_len + 1.0
                    && p.d > -2.5
                    && p.d < self.road.width() + 2.5
            });
            let can_stop = me.v * me.v / (2.0 * gap.max(0.1)) <= 7.0;
            if busy && can_stop {
                let a = me.idm.accel(me.v, v0, Some((gap + me.idm.s0 - 0.5, 0.0)));
                out = Some(out.map_or((a, Constraint::Crosswalk), |o| {
                    if a < o.0 {
                        (a, Constraint::Crosswalk)
                    } else {
                        o
                    }
                }));
            }
        }
        out
    }

    /// Decides once per light whether an amber light is run (cannot stop comfortably).
    fn light_decisions(&mut self) {
        for v in &mut self.vehicles {
            for (k, l) in self.road.lights.iter().enumerate() {
                let gap = l.s - (v.s + v.length / 2.0);
                if l.state == LightState::Green {
                    if matches!(v.light_decision, Some((lk, _)) if lk == k) {
                        v.light_decision = None;
                    }
                    continue;
                }
                if !(-0.5..=LOOK_AHEAD).contains(&gap)
                    || matches!(v.light_decision, Some((lk, _)) if lk == k)
                {
                    continue;
                }
                let need = v.v * v.v / (2.0 * gap.max(0.1));
                let limit = if l.state == LightState::Amber {
                    self.amber_stop_decel
                } else {
                    MAX_DECEL - 1.0
                };
                v.light_decision = Some((k, need > limit));
            }
        }
    }

    fn update_peds(&mut self) {
        let (t, dt, w) = (self.t, self.dt, self.road.width());
        for p in &mut self.peds {
            if let Some(ts) = p.step_out {
                if t >= ts && p.vd == 0.0 && p.crossing {
                    p.vd = if p.target_d > p.d {
                        p.walk_speed
                    } else {
                        -p.walk_speed
                    };
                }
            }
            p.s += p.vs * dt;
            p.d += p.vd * dt;
            if p.crossing && p.vd != 0.0 && (p.d - p.target_d) * p.vd.signum() >= 0.0 {
                p.d = p.target_d;
                p.vd = 0.0;
                p.crossing = false;
                p.step_out = None;
            }
            let _ = w;
        }
    }

    /// One integration step of length dt.
    pub fn step(&mut self) {
        for l in &mut self.road.lights {
            l.update(self.t);
        }
        self.update_peds();
        self.light_decisions();
        self.sort();
        let lw = self.road.lane_width;
        let acc: Vec<(f64, Constraint)> = (0..self.vehicles.len())
            .map(|i| self.accel_in(i, self.vehicles[i].band(lw)))
            .collect();
        super::mobil::lane_changes(self, &acc);
        self.integrate(&acc);
        self.t += self.dt;
        self.step += 1;
        // Vehicles left the road: keep the index valid for readers between steps.
        self.sort();
        self.check_collisions();
    }

    fn integrate(&mut self, acc: &[(f64, Constraint)]) {
        let (dt, lc_s) = (self.dt, self.lane_change_s);
        let _ = lc_s;
        let external = self.ego_command;
        for (i, (v, &(a, c))) in self.vehicles.iter_mut().zip(acc).enumerate() {
            if i == 0 {
                if let Some(cmd) = external {
                    integrate_external(v, &self.road, cmd, dt);
                    continue;
                }
            }
            v.a = a;
            v.constraint = c;
            let v_new = (v.v + a * dt).max(0.0);
            v.s += 0.5 * (v.v + v_new) * dt;
            v.v = v_new;
            if let Some((_, target)) = v.forced_brake {
                if v.v <= target {
                    v.forced_brake = None;
                }
            }
            if let Some(mut lc) = v.lc {
                // Lateral motion slows with the vehicle, so nobody slides sideways at standstill.
                let span = (lc.to_d - lc.from_d).abs().max(1e-6);
                let (_, df_now) = smoothstep(lc.progress);
                // Progress rate so that the lateral speed stays within tan(MAX_LC_YAW) · v.
                let cap = v.v * MAX_LC_YAW.tan() / (span * df_now.max(0.3));
                let rate = (1.0 / lc.duration).min(cap);
                lc.progress = (lc.progress + rate * dt).min(1.0);
                let (f, df) = smoothstep(lc.progress);
                v.d = lc.from_d + (lc.to_d - lc.from_d) * f;
                v.lat_v = (lc.to_d - lc.from_d) * df * rate;
                if lc.progress >= 1.0 {
                    v.lc = None;
                    v.lat_v = 0.0;
                    v.cutting_in = false;
                    v.last_lc = self.t;
                } else {
                    v.lc = Some(lc);
                }
            }
            if v.v > 0.05 {
                v.yaw = v.lat_v.atan2(v.v);
            }
        }
        let (ego_s, end) = (self.vehicles[0].s, self.road.length() - 5.0);
        let mut k = 0;
        self.vehicles.retain(|v| {
            k += 1;
            k == 1 || (v.s < end && v.s > ego_s - 300.0)
        });
    }

    /// Oriented-box overlap of the ego with every vehicle, obstacle and pedestrian, in (s, d).
    fn check_collisions(&mut self) {
        let ego = self.vehicles[0].clone();
        let contact =
            |party: String, kind, other_v: f64, from_behind: bool, other_merging| Contact {
                party,
                kind,
                t: self.t,
                ego_speed: ego.v,
                ego_lateral_speed: ego.lat_v,
                other_speed: other_v,
                from_behind,
                other_merging,
            };
        let mut hits = Vec::new();
        for o in &self.vehicles[1..] {
            if (o.s - ego.s).abs() < 12.0 && obb_overlap(&ego, o) {
                let what = if o.cutting_in {
                    "cutting-in "
                } else if o.lc.is_some() {
                    "lane-changing "
                } else {
                    ""
                };
                let text = format!(
                    "{what}vehicle {} at t={:.2}s (ego s={:.1} d={:.2} v={:.1} lc={}; other s={:.1} d={:.2} v={:.1} lane {})",
                    o.id, self.t, ego.s, ego.d, ego.v, ego.lc.is_some(), o.s, o.d, o.v, o.lane
                );
                // Its centre behind the ego's: it ran into the ego from behind.
                let c = contact(
                    format!("vehicle {}", o.id),
                    ContactKind::Vehicle,
                    o.v,
                    o.s < ego.s,
                    o.lc.is_some(),
                );
                hits.push((text, c));
            }
        }
        let ego_box = corners(ego.s, ego.d, ego.length, ego.width, ego.yaw);
        for (k, o) in self.obstacles.iter().enumerate() {
            let b = [(o.s0, o.d0), (o.s1, o.d0), (o.s1, o.d1), (o.s0, o.d1)];
            if sat(&ego_box, &b) {
                let party = format!("{} {k}", o.kind.as_str());
                let text = format!("{party} at t={:.2}s (ego v={:.1})", self.t, ego.v);
                hits.push((
                    text,
                    contact(party, ContactKind::Obstacle, 0.0, false, false),
                ));
            }
        }
        for (k, p) in self.peds.iter().enumerate() {
            let b = corners(p.s, p.d, 2.0 * PED_RADIUS, 2.0 * PED_RADIUS, 0.0);
            if sat(&ego_box, &b) {
                let party = format!("pedestrian {k}");
                let text = format!("{party} at t={:.2}s (ego v={:.1})", self.t, ego.v);
                let speed = p.vd.hypot(p.vs);
                hits.push((
                    text,
                    contact(party, ContactKind::Pedestrian, speed, false, false),
                ));
            }
        }
        // One entry per other party: the first contact.
        for (h, c) in hits {
            let party: String = h.split(" at t=").next().unwrap_or("").to_string();
            if !self.collisions.iter().any(|c| c.starts_with(&party)) {
                self.collisions.push(h);
                self.contacts.push(c);
            }
        }
    }
}

pub(crate) fn corners(s: f64, d: f64, l: f64, w: f64, yaw: f64) -> [(f64, f64); 4] {
    let (sn, cs) = yaw.sin_cos();
    let pts = [
        (l / 2.0, w / 2.0),
        (-l / 2.0, w / 2.0),
        (-l / 2.0, -w / 2.0),
        (l / 2.0, -w / 2.0),
    ];
    pts.map(|(a, b)| (s + cs * a - sn * b, d + sn * a + cs * b))
}

fn obb_overlap(a: &Vehicle, b: &Vehicle) -> bool {
    sat(
        &corners(a.s, a.d, a.length, a.width, a.yaw),
        &corners(b.s, b.d, b.length, b.width, b.yaw),
    )
}

/// Separating-axis test for two convex quadrilaterals.
pub(crate) fn sat(a: &[(f64, f64); 4], b: &[(f64, f64); 4]) -> bool {
    for poly in [a, b] {
        for k in 0..4 {
            let (p, q) = (poly[k], poly[(k + 1) % 4]);
            let axis = (q.1 - p.1, p.0 - q.0);
            let proj = |pts: &[(f64, f64); 4]| {
                pts.iter()
                    .map(|c| c.0 * axis.0 + c.1 * axis.1)
                    .fold((f64::MAX, f64::MIN), |m, x| (m.0.min(x), m.1.max(x)))
            };
            let (pa, pb) = (proj(a), proj(b));
            if pa.1 <= pb.0 || pb.1 <= pa.0 {
                return false;
            }
        }
    }
    true
}

/// A fresh IDM for a vehicle of a given desired speed and headway.
pub(crate) fn idm(v0: f64, t: f64, truck: bool) -> Idm {
    if truck {
        Idm {
            v0: v0.min(25.0),
            t: t + 0.3,
            s0: 3.0,
            a: 0.8,
            b: 2.0,
        }
    } else {
        Idm {
            v0,
            t,
            s0: 2.5,
            a: 1.4,
            b: 2.0,
        }
    }
}
