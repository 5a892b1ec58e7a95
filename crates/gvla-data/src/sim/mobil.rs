//! MOBIL-style lane changes (Kesting, Treiber, Helbing 2007): change when the own gain plus a
//! politeness-weighted gain of the new follower beats a threshold, and only if the new
//! follower need not brake harder than `b_safe`. Blocked lanes force (mandatory) changes.

use super::agents::{Constraint, LaneChange, Vehicle};
use super::world::{overlaps, World};

const THRESHOLD: f64 = 0.2;
const MANDATORY_BONUS: f64 = 4.0;
/// Distance within which a blocked lane forces a change, m.
const MANDATORY_RANGE: f64 = 140.0;

struct Params {
    b_safe: f64,
    min_lead_gap: f64,
    min_follow_gap: f64,
    cooldown: f64,
}

fn params(v: &Vehicle, mandatory: bool) -> Params {
    match (v.ego, mandatory) {
        // The expert keeps generous gaps; mandatory changes accept firmer braking behind.
        (true, false) => Params {
            b_safe: 1.5,
            min_lead_gap: 6.0 + 0.4 * v.v,
            min_follow_gap: 6.0 + 0.3 * v.v,
            cooldown: 5.0,
        },
        (true, true) => Params {
            b_safe: 2.5,
            min_lead_gap: 4.0 + 0.2 * v.v,
            min_follow_gap: 4.0 + 0.2 * v.v,
            cooldown: 1.0,
        },
        (false, false) => Params {
            b_safe: 2.0,
            min_lead_gap: 3.0,
            min_follow_gap: 3.0 + 0.2 * v.v,
            cooldown: 4.0,
        },
        (false, true) => Params {
            b_safe: 3.0,
            min_lead_gap: 2.0,
            min_follow_gap: 2.0 + 0.1 * v.v,
            cooldown: 1.0,
        },
    }
}

/// Whether `lane` is blocked ahead of a vehicle at `s` (obstacle, closure or ramp end).
pub(crate) fn lane_blocked(world: &World, lane: i32, s_from: f64, range: f64) -> bool {
    let lw = world.road.lane_width;
    let band = (lane as f64 * lw, (lane + 1) as f64 * lw);
    let obstacle = world
        .obstacles
        .iter()
        .any(|o| overlaps(band, (o.d0, o.d1)) && o.s1 > s_from - 5.0 && o.s0 < s_from + range);
    let ramp_end = lane < 0 && world.road.ramp.is_some_and(|r| r.s_end < s_from + range);
    obstacle || ramp_end
}

fn lane_exists(world: &World, lane: i32, s: f64) -> bool {
    lane >= 0 && lane < world.road.lanes as i32 || (lane == -1 && world.road.ramp_at(s))
}

/// Incentive of vehicle `i` to move to `lane` (None = not allowed or unsafe).
fn incentive(world: &World, i: usize, lane: i32, a_now: f64, mandatory: bool) -> Option<f64> {
    let me = &world.vehicles[i];
    let p = params(me, mandatory);
    let lw = world.road.lane_width;
    let c = world.road.lane_center(lane);
    let band = (c - me.width / 2.0, c + me.width / 2.0);
    if !lane_exists(world, lane, me.s) || lane == -1 || lane_blocked(world, lane, me.s, 60.0) {
        return None;
    }
    let (a_new, _) = world.accel_in(i, band);
    if let Some((j, gap)) = world.leader_in(i, band) {
        let o = &world.vehicles[j];
        // Kinematic braking the changer would need behind its new leader.
        let need = if o.v < me.v {
            (me.v - o.v).powi(2) / (2.0 * (gap - 2.0).max(0.1))
        } else {
            0.0
        };
        let limit = if me.ego { 1.5 } else { p.b_safe };
        if gap < p.min_lead_gap || need > limit {
            return None;
        }
    }
    let mut follower_gain = 0.0;
    if let Some((f, gap)) = world.follower_in(i, band) {
        let fo = &world.vehicles[f];
        if gap < p.min_follow_gap {
            return None;
        }
        let v0 = world.desired_speed(f);
        let a_f_new = fo.idm.accel(fo.v, v0, Some((gap, me.v)));
        if a_f_new < -p.b_safe || (fo.ego && a_f_new < -1.0) {
            return None;
        }
        follower_gain = a_f_new - fo.a;
    }
    if me.ego && a_new < -1.5 && !mandatory {
        return None;
    }
    let bias = if lane < me.lane {
        world.keep_right_bias
    } else {
        -world.keep_right_bias
    };
    let _ = lw;
    Some(a_new - a_now + me.politeness * follower_gain + bias - THRESHOLD)
}

/// Starts the lane changes decided this step. Decisions are taken in index order and each
/// one is visible to the next (the changer's band already covers its target lane).
pub(crate) fn lane_changes(world: &mut World, acc: &[(f64, Constraint)]) {
    for (i, &(a_now, _)) in acc.iter().enumerate() {
        let me = &world.vehicles[i];
        // An externally driven ego changes lanes through its controller, not MOBIL.
        let external = i == 0 && world.ego_command.is_some();
        if external || me.lc.is_some() || me.v < 1.0 {
            continue;
        }
        let blocked = lane_blocked(world, me.lane, me.s, MANDATORY_RANGE.min(4.0 + me.v * 6.0));
        let period = if blocked {
            3
        } else if me.ego {
            15
        } else {
            30
        };
        if !(world.step + u64::from(me.id) * 7).is_multiple_of(period) {
            continue;
        }
        if world.t - me.last_lc < params(me, blocked).cooldown {
            continue;
        }
        let mut best: Option<(f64, i32)> = None;
        for lane in [me.lane - 1, me.lane + 1] {
            let Some(mut gain) = incentive(world, i, lane, a_now, blocked) else {
                continue;
            };
            if blocked {
                gain += MANDATORY_BONUS;
            }
            if gain > 0.0 && best.is_none_or(|b| gain > b.0) {
                best = Some((gain, lane));
            }
        }
        if let Some((_, lane)) = best {
            start_lane_change(world, i, lane);
        }
    }
}

pub(crate) fn start_lane_change(world: &mut World, i: usize, lane: i32) {
    let to_d = world.road.lane_center(lane);
    let duration = world.lane_change_s;
    let v = &mut world.vehicles[i];
    v.lc = Some(LaneChange {
        from_d: v.d,
        to_d,
        progress: 0.0,
        duration,
    });
    v.lane = lane;
}
