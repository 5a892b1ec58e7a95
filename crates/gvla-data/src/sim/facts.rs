//! The privileged scene facts at a decision (what the expert knew), and the expert's
//! manoeuvre label, read from what it did over the next seconds.

use super::agents::Constraint;
use super::world::World;
use gvla_core::{
    AgentFact, LeadFact, LightFact, Maneuver, ObstacleFact, PedestrianFact, SceneFacts,
};

/// What the recorder keeps of the ego at every logged step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EgoRecord {
    pub t: f64,
    pub v: f64,
    pub a: f64,
    /// −1 / 0 / +1: changing right / not / left.
    pub lane_change: i8,
    pub constraint: Constraint,
}

const FACT_RANGE: f64 = 80.0;

pub(crate) fn scene_facts(w: &World) -> SceneFacts {
    let ego = w.ego();
    let lw = w.road.lane_width;
    let lane = w.road.lane_at(ego.s, ego.d);
    let lead = w.leader_in(0, ego.band(lw)).and_then(|(j, gap)| {
        let o = &w.vehicles[j];
        (gap < FACT_RANGE).then(|| LeadFact {
            gap_m: gap,
            speed_mps: o.v,
            braking: o.braking(),
            emergency: o.emergency(),
        })
    });
    let lead_id = w.leader_in(0, ego.band(lw)).map(|(j, _)| w.vehicles[j].id);
    let mut neighbours: Vec<AgentFact> = w.vehicles[1..]
        .iter()
        .filter(|o| Some(o.id) != lead_id && o.s - ego.s < FACT_RANGE && ego.s - o.s < 30.0)
        .map(|o| AgentFact {
            ahead_m: o.s - ego.s,
            lateral_m: o.d - ego.d,
            speed_mps: o.v,
            lane_offset: w.road.lane_at(o.s, o.d) - lane,
            braking: o.braking(),
            // Moving into the ego's lane from another, level with or ahead of the ego.
            cutting_in: o.lc.is_some()
                && o.lane == ego.lane
                && (o.d - ego.d).abs() > 0.5
                && o.front() > ego.rear(),
        })
        .filter(|a| a.lane_offset.abs() <= 1)
        .collect();
    neighbours.sort_by(|a, b| a.ahead_m.abs().total_cmp(&b.ahead_m.abs()));
    neighbours.truncate(6);
    let light = w
        .road
        .lights
        .iter()
        .filter(|l| l.s - ego.front() > -1.0 && l.s - ego.front() < 120.0)
        .min_by(|a, b| a.s.total_cmp(&b.s))
        .map(|l| LightFact {
            state: l.state,
            distance_m: l.s - ego.front(),
        });
    let pedestrians = w
        .peds
        .iter()
        .filter(|p| p.s - ego.s > -5.0 && p.s - ego.s < FACT_RANGE)
        .map(|p| PedestrianFact {
            ahead_m: p.s - ego.s,
            lateral_m: p.d - ego.d,
            crossing: p.crossing,
        })
        .collect();
    let obstacles = w
        .obstacles
        .iter()
        .filter(|o| o.s1 > ego.rear() && o.s0 - ego.s < 120.0)
        .map(|o| ObstacleFact {
            kind: o.kind.as_str().to_string(),
            ahead_m: o.s0 - ego.s,
            lane_offset: o.lane - lane,
        })
        .collect();
    SceneFacts {
        ego_speed_mps: ego.v,
        speed_limit_mps: w.road.speed_limit,
        lane_index: lane.max(0) as u32,
        lane_count: w.road.lanes,
        curvature: w.road.curvature(ego.s + 20.0),
        urban: w.road.urban,
        lead,
        neighbours,
        light,
        pedestrians,
        obstacles,
        ..SceneFacts::default()
    }
}

/// The expert's manoeuvre at record index `i`: a lane change under way or starting within 2 s;
/// else yielding (to a pedestrian or a merging vehicle) within 3 s; else stopping within the
/// horizon; else slowing down; else keeping the lane.
pub(crate) fn maneuver(rec: &[EgoRecord], i: usize, horizon_s: f64) -> Maneuver {
    let t0 = rec[i].t;
    let window = |secs: f64| rec[i..].iter().take_while(move |r| r.t <= t0 + secs + 1e-9);
    if let Some(r) = window(2.0).find(|r| r.lane_change != 0) {
        return if r.lane_change > 0 {
            Maneuver::ChangeLeft
        } else {
            Maneuver::ChangeRight
        };
    }
    let yields = window(3.0).any(|r| {
        matches!(
            r.constraint,
            Constraint::Crosswalk | Constraint::Pedestrian | Constraint::Merger
        ) && r.a < -0.3
    });
    if yields {
        return Maneuver::Yield;
    }
    if window(horizon_s).any(|r| r.v < 0.5) {
        return Maneuver::Stop;
    }
    let v3 = window(3.0).last().map_or(rec[i].v, |r| r.v);
    let hard = window(2.0).any(|r| r.a < -1.5);
    if v3 < rec[i].v - 2.0 || hard {
        return Maneuver::SlowDown;
    }
    Maneuver::KeepLane
}
