//! Per-scene closed-loop scores, NAVSIM PDMS-style (definitions in docs/closed-loop.md):
//! no at-fault collision (NC), drivable-area compliance (DAC), time to collision (TTC),
//! ego progress relative to the expert (EP), comfort (C), and
//! PDMS = NC × DAC × (5·TTC + 5·EP + 2·C) / 12.

use gvla_core::{mean, unwrap_angles};
use gvla_data::{Contact, ContactKind};
use serde::{Deserialize, Serialize};

use crate::engine::{Sample, SceneRun};
use crate::planner::Tier;

/// Below this speed the ego counts as stationary (a collision is then not its fault, and
/// no TTC violation is counted), m/s.
pub const STATIONARY_MPS: f64 = 0.5;
/// A vehicle hitting the ego from behind is not the ego's fault unless the ego was moving
/// sideways faster than this (cutting in front of it), m/s.
pub const LATERAL_MPS: f64 = 0.5;
/// TTC below this, while moving, is a violation, s.
pub const TTC_THRESHOLD_S: f64 = 0.9;
/// EP is 1 where the expert itself progressed less than this, m.
pub const EP_MIN_EXPERT_M: f64 = 5.0;
/// Comfort bounds (NAVSIM's): longitudinal acceleration in [−4.05, 2.40] m/s², |lateral
/// acceleration| ≤ 4.89 m/s², |jerk| ≤ 4.13 m/s³, |yaw rate| ≤ 0.95 rad/s, |yaw
/// acceleration| ≤ 1.93 rad/s².
pub const COMFORT: Comfort = Comfort {
    min_lon_accel: -4.05,
    max_lon_accel: 2.40,
    max_lat_accel: 4.89,
    max_jerk: 4.13,
    max_yaw_rate: 0.95,
    max_yaw_accel: 1.93,
};
/// Half-width of the central differences behind the comfort derivatives, s.
pub const DIFF_HALF_S: f64 = 0.25;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Comfort {
    pub min_lon_accel: f64,
    pub max_lon_accel: f64,
    pub max_lat_accel: f64,
    pub max_jerk: f64,
    pub max_yaw_rate: f64,
    pub max_yaw_accel: f64,
}

/// One scene's scores under one strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneScores {
    pub scene: usize,
    pub event: String,
    pub event_fired: bool,
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub ep: f64,
    pub comfort: f64,
    pub pdms: f64,
    pub progress_m: f64,
    pub expert_progress_m: f64,
    /// The at-fault collisions (party and time).
    pub at_fault: Vec<String>,
    pub collisions: usize,
    pub min_ttc_s: Option<f64>,
    pub max_off_road_m: f64,
    pub decisions: usize,
    pub slow_decisions: usize,
    /// Mean applied decision latency, ms (`None`: no decision).
    pub mean_latency_ms: Option<f64>,
    pub takeover_s: Option<f64>,
}

/// Whether a contact is the ego's fault (docs/closed-loop.md).
pub fn at_fault(c: &Contact) -> bool {
    if c.ego_speed < STATIONARY_MPS {
        return false;
    }
    !(c.kind == ContactKind::Vehicle && c.from_behind && c.ego_lateral_speed.abs() < LATERAL_MPS)
}

/// NC: 0 after an at-fault collision with a vehicle or pedestrian, 0.5 after one with a
/// static obstacle only, else 1.
fn nc(at_fault: &[&Contact]) -> f64 {
    if at_fault.iter().any(|c| c.kind != ContactKind::Obstacle) {
        0.0
    } else if at_fault.is_empty() {
        1.0
    } else {
        0.5
    }
}

/// 1 when every comfort bound holds over `w` (central differences of ±[`DIFF_HALF_S`]).
fn comfort(w: &[Sample], hz: f64) -> f64 {
    let m = ((DIFF_HALF_S * hz).round() as usize).max(1);
    if w.len() < 4 * m + 1 {
        return 1.0;
    }
    let span = 2.0 * m as f64 / hz;
    let diff = |x: &[f64]| -> Vec<f64> {
        (m..x.len() - m)
            .map(|i| (x[i + m] - x[i - m]) / span)
            .collect()
    };
    let v: Vec<f64> = w.iter().map(|s| s.v).collect();
    let th = unwrap_angles(&w.iter().map(|s| s.pose.theta).collect::<Vec<_>>());
    let (acc, yaw_rate) = (diff(&v), diff(&th));
    let (jerk, yaw_acc) = (diff(&acc), diff(&yaw_rate));
    let b = COMFORT;
    let lon_ok = acc
        .iter()
        .all(|&a| a >= b.min_lon_accel && a <= b.max_lon_accel);
    let lat_ok = yaw_rate
        .iter()
        .zip(&v[m..])
        .all(|(&r, &v)| (r * v).abs() <= b.max_lat_accel && r.abs() <= b.max_yaw_rate);
    let d2_ok = jerk.iter().all(|j| j.abs() <= b.max_jerk)
        && yaw_acc.iter().all(|y| y.abs() <= b.max_yaw_accel);
    f64::from(u8::from(lon_ok && lat_ok && d2_ok))
}

fn window(run: &SceneRun, (t0, t1): (f64, f64)) -> &[Sample] {
    let lo = run.samples.partition_point(|s| s.t < t0 - 1e-9);
    let hi = run.samples.partition_point(|s| s.t <= t1 + 1e-9);
    &run.samples[lo..hi.max(lo)]
}

fn progress(w: &[Sample]) -> f64 {
    match (w.first(), w.last()) {
        (Some(a), Some(b)) => b.s - a.s,
        _ => 0.0,
    }
}

/// Scores `run` over the scene-time window `win`, against the expert's run of the scene.
pub fn score_scene(run: &SceneRun, expert: &SceneRun, win: (f64, f64), hz: f64) -> SceneScores {
    let w = window(run, win);
    let contacts: Vec<&Contact> = run
        .contacts
        .iter()
        .filter(|c| c.t <= win.1 + 1e-9)
        .collect();
    let faults: Vec<&Contact> = contacts.iter().copied().filter(|c| at_fault(c)).collect();
    let moving_ttc = w
        .iter()
        .filter(|s| s.v >= STATIONARY_MPS)
        .filter_map(|s| s.ttc)
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.min(t))));
    let max_off_road_m = w.iter().map(|s| s.off_road_m).fold(0.0, f64::max);
    let (p, pe) = (progress(w), progress(window(expert, win)));
    let ep = if pe < EP_MIN_EXPERT_M {
        1.0
    } else {
        (p / pe).clamp(0.0, 1.0)
    };
    let (nc, dac) = (nc(&faults), f64::from(u8::from(max_off_road_m <= 0.0)));
    let ttc = f64::from(u8::from(moving_ttc.is_none_or(|t| t >= TTC_THRESHOLD_S)));
    let c = comfort(w, hz);
    let lat: Vec<f64> = run.decisions.iter().map(|d| d.latency_ms).collect();
    SceneScores {
        scene: run.scene,
        event: run.event.as_str().to_string(),
        event_fired: run.event_fired,
        nc,
        dac,
        ttc,
        ep,
        comfort: c,
        pdms: nc * dac * (5.0 * ttc + 5.0 * ep + 2.0 * c) / 12.0,
        progress_m: p,
        expert_progress_m: pe,
        at_fault: faults
            .iter()
            .map(|c| format!("{} at t={:.2}s", c.party, c.t))
            .collect(),
        collisions: contacts.len(),
        min_ttc_s: moving_ttc,
        max_off_road_m,
        decisions: run.decisions.len(),
        slow_decisions: run
            .decisions
            .iter()
            .filter(|d| d.tier == Tier::Slow)
            .count(),
        mean_latency_ms: mean(&lat),
        takeover_s: run.takeover_s,
    }
}

/// Position deviation of `run` from `expert` at every step of `win`: (mean, max), m.
pub fn deviation(run: &SceneRun, expert: &SceneRun, win: (f64, f64)) -> (f64, f64) {
    let (a, b) = (window(run, win), window(expert, win));
    let d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p.pose.x - q.pose.x).hypot(p.pose.y - q.pose.y))
        .collect();
    (
        mean(&d).unwrap_or(0.0),
        d.iter().copied().fold(0.0, f64::max),
    )
}
