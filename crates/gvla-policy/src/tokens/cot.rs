//! Chain-of-thought labelling (GovernorVLA §IV-D): a scene description and a move
//! justification with driving priors, from the privileged scene facts and the expert's
//! future. Behind [`CotLabeller`] so that a VLM annotator can replace the templates.
//! Numbers are rounded coarsely (speeds to 1 m/s, distances to 5 m) so the word
//! vocabulary stays compact for the micro VLA.

use gvla_core::{EventKind, LightState, Maneuver, SceneFacts, Waypoint};
use gvla_data::Decision;

/// Produces the chain of thought z for a decision.
pub trait CotLabeller: Send + Sync {
    fn name(&self) -> &str;
    fn label(&self, d: &Decision) -> String;
    /// Words the labeller can write beyond those of the training decisions (e.g. every
    /// number it may print), so that a withheld region's values are not `UNK`.
    fn vocabulary(&self) -> Vec<String> {
        Vec::new()
    }
}

/// Largest whole number the template prints (speeds up to 60 m/s, the risk quantities).
pub const MAX_NUMBER: i64 = 100;

/// The built-in template labeller.
#[derive(Debug, Clone, Copy, Default)]
pub struct TemplateLabeller;

impl CotLabeller for TemplateLabeller {
    fn name(&self) -> &str {
        "template-v2"
    }

    fn label(&self, d: &Decision) -> String {
        let scene = describe_scene(&d.facts);
        let risk = assess_risk(&d.facts);
        let plan = speed_plan(&d.history, &d.future, 0.25);
        let mv = justify(&d.facts);
        format!("scene: {scene}. risk: {risk}. move: {mv}. plan: {plan}.")
    }

    fn vocabulary(&self) -> Vec<String> {
        (0..=MAX_NUMBER).map(|n| n.to_string()).collect()
    }
}

/// The default labeller's chain of thought for one decision.
pub fn label_cot(d: &Decision) -> String {
    TemplateLabeller.label(d)
}

/// A whole number in the printed range (the vocabulary covers 0..=MAX_NUMBER).
fn num(x: f64) -> i64 {
    (x.max(0.0).round() as i64).min(MAX_NUMBER)
}

/// Comfortable braking a careful driver plans with, m/s².
const COMFORT_DECEL: f64 = 3.0;
/// Stand-still margin kept before a stop line, a pedestrian or an obstacle, m.
const STOP_MARGIN: f64 = 5.0;

/// Deceleration needed to stop within `dist` metres from `v` m/s, m/s² (v² / 2d).
fn decel_to_stop(v: f64, dist: f64) -> f64 {
    let d = (dist - STOP_MARGIN).max(0.5);
    v * v / (2.0 * d)
}

/// The quantities a careful driver reasons with, all observable at time t: headway and
/// time to collision to the lead, the deceleration needed to match it or to stop before a
/// red light, a crossing pedestrian or an obstacle in the lane, and the stopping distance.
fn assess_risk(f: &SceneFacts) -> String {
    let v = f.ego_speed_mps.max(0.0);
    let mut parts = Vec::new();
    let mut need: f64 = 0.0;
    if let Some(l) = &f.lead {
        if v > 0.5 && l.gap_m < 100.0 {
            parts.push(format!("headway {} s", num((l.gap_m / v).min(9.0))));
        }
        let closing = v - l.speed_mps;
        if closing > 0.3 && l.gap_m < 100.0 {
            let ttc = l.gap_m / closing;
            parts.push(if ttc < 10.0 {
                format!("ttc {} s", num(ttc))
            } else {
                "ttc long".into()
            });
            let d = (l.gap_m - STOP_MARGIN).max(0.5);
            need = need.max(closing * closing / (2.0 * d));
        }
    }
    if let Some(l) = &f.light {
        if l.state != LightState::Green && l.distance_m < 80.0 && l.distance_m > 0.0 {
            need = need.max(decel_to_stop(v, l.distance_m));
        }
    }
    if let Some(p) = f
        .pedestrians
        .iter()
        .filter(|p| p.crossing && p.ahead_m > 0.0 && p.ahead_m < 80.0)
        .min_by(|a, b| a.ahead_m.total_cmp(&b.ahead_m))
    {
        need = need.max(decel_to_stop(v, p.ahead_m));
    }
    if let Some(o) = f
        .obstacles
        .iter()
        .filter(|o| o.lane_offset == 0 && o.ahead_m > 0.0 && o.ahead_m < 100.0)
        .min_by(|a, b| a.ahead_m.total_cmp(&b.ahead_m))
    {
        if v > 0.5 {
            parts.push(format!("obstacle in {} s", num((o.ahead_m / v).min(30.0))));
        }
        need = need.max(decel_to_stop(v, o.ahead_m));
    }
    parts.push(format!("stop {} m", dist5(v * v / (2.0 * COMFORT_DECEL))));
    parts.push(if need < 0.5 {
        "brake 0".into()
    } else {
        format!(
            "brake {}{}",
            num(need.min(12.0)),
            if need > COMFORT_DECEL { " hard" } else { "" }
        )
    });
    parts.join(", ")
}

fn dist5(m: f64) -> String {
    if m > 100.0 {
        "far".into()
    } else {
        format!("{}", ((m.max(0.0) / 5.0).round() * 5.0) as i64)
    }
}

fn side(offset: i32) -> &'static str {
    match offset.signum() {
        1 => "left",
        -1 => "right",
        _ => "ego",
    }
}

fn describe_scene(f: &SceneFacts) -> String {
    let mut parts = vec![format!(
        "{}, {} lanes, lane {}, speed {} limit {}",
        if f.urban { "urban" } else { "highway" },
        f.lane_count,
        f.lane_index + 1,
        num(f.ego_speed_mps),
        num(f.speed_limit_mps),
    )];
    if f.curvature.abs() > 0.002 {
        parts.push(format!(
            "bends {}",
            if f.curvature > 0.0 { "left" } else { "right" }
        ));
    }
    if let Some(l) = &f.lead {
        let how = if l.emergency {
            "braking hard"
        } else if l.braking {
            "braking"
        } else {
            "moving"
        };
        parts.push(format!("lead {} m {how}", dist5(l.gap_m)));
    }
    if let Some(a) = f.neighbours.iter().find(|a| a.cutting_in) {
        parts.push(format!(
            "cut in from {} {} m",
            side(a.lane_offset),
            dist5(a.ahead_m)
        ));
    }
    if let Some(l) = &f.light {
        if l.distance_m < 80.0 {
            let s = match l.state {
                LightState::Green => "green",
                LightState::Amber => "amber",
                LightState::Red => "red",
            };
            parts.push(format!("light {s} {} m", dist5(l.distance_m)));
        }
    }
    if let Some(p) = f
        .pedestrians
        .iter()
        .filter(|p| p.ahead_m > 0.0)
        .min_by(|a, b| a.ahead_m.total_cmp(&b.ahead_m))
    {
        let what = if p.crossing {
            "pedestrian crossing"
        } else {
            "pedestrian kerb"
        };
        parts.push(format!("{what} {} m", dist5(p.ahead_m)));
    }
    if let Some(o) = f
        .obstacles
        .iter()
        .filter(|o| o.ahead_m > 0.0)
        .min_by(|a, b| a.ahead_m.total_cmp(&b.ahead_m))
    {
        let what = match o.kind.as_str() {
            "stalled_vehicle" => "stalled car",
            "debris" => "debris",
            "lane_closure" => "lane closed",
            _ => "obstacle",
        };
        parts.push(format!(
            "{what} {} lane {} m",
            side(o.lane_offset),
            dist5(o.ahead_m)
        ));
    }
    parts.join(", ")
}

/// The move statement and why a careful driver makes it.
fn justify(f: &SceneFacts) -> String {
    let mv = match f.maneuver {
        Maneuver::KeepLane => "keep lane",
        Maneuver::ChangeLeft => "change left",
        Maneuver::ChangeRight => "change right",
        Maneuver::SlowDown => "slow down",
        Maneuver::Stop => "stop",
        Maneuver::Yield => "yield",
    };
    let why = match f.event {
        EventKind::LeadEmergencyBrake => "lead brakes hard, brake early",
        EventKind::CutIn => "car cuts in, open the gap",
        EventKind::StalledVehicle => "stalled car blocks lane, pass if free",
        EventKind::Debris => "debris ahead, steer around or slow",
        EventKind::PedestrianCrossing => "pedestrian may cross, give way",
        EventKind::LightAmberRed => "light turns red, stop at the line",
        EventKind::LaneClosureMerge => "lane closes, merge early",
        EventKind::OnRampMerge => "ramp traffic merges, let it in",
        EventKind::None => match f.maneuver {
            Maneuver::KeepLane => "road clear, hold the lane",
            Maneuver::ChangeLeft | Maneuver::ChangeRight => "target lane free",
            _ => "keep a safe gap",
        },
    };
    format!("{mv}, {why}")
}

/// Meta-action from the expert's future: the speed change over the horizon and its
/// lateral displacement, as a careful driver would announce them.
fn speed_plan(history: &[Waypoint], future: &[Waypoint], dt: f64) -> String {
    let v0 = history.get(1).map_or(0.0, |w| w.dx.hypot(w.dy) / dt);
    let n = future.len();
    let v1 = match n {
        0 => v0,
        1 => future[0].dx.hypot(future[0].dy) / dt,
        _ => future[n - 1].xy_dist(&future[n - 2]) / dt,
    };
    let dv = v1 - v0;
    let speed = if v1 < 0.5 {
        "come to a stop".to_string()
    } else if dv < -4.0 {
        format!("brake hard to {}", num(v1))
    } else if dv < -1.0 {
        format!("slow to {}", num(v1))
    } else if dv > 1.0 {
        format!("speed up to {}", num(v1))
    } else {
        format!("hold {}", num(v1))
    };
    let lat = future.last().map_or(0.0, |w| w.dy);
    let lateral = if lat > 1.5 {
        ", left"
    } else if lat < -1.5 {
        ", right"
    } else {
        ""
    };
    format!("{speed}{lateral}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use gvla_core::{LeadFact, PedestrianFact};

    fn decision(facts: SceneFacts, v0: f64, v1: f64) -> Decision {
        let dt = 0.25;
        let history = (0..9)
            .map(|k| Waypoint::new(-v0 * dt * k as f64, 0.0, 0.0))
            .collect();
        // Constant deceleration from v0 to v1 over 6 s.
        let a = (v1 - v0) / 6.0;
        let future = (1..=24)
            .map(|k| {
                let t = k as f64 * dt;
                Waypoint::new(v0 * t + 0.5 * a * t * t, 0.0, 0.0)
            })
            .collect();
        Decision {
            id: "x".into(),
            scene_id: "s".into(),
            region: "us".into(),
            t_s: 0.0,
            history,
            future,
            image_png: vec![],
            facts,
        }
    }

    #[test]
    fn emergency_brake_is_described_and_justified() {
        let facts = SceneFacts {
            ego_speed_mps: 20.0,
            speed_limit_mps: 25.0,
            lane_count: 2,
            lead: Some(LeadFact {
                gap_m: 23.0,
                speed_mps: 10.0,
                braking: true,
                emergency: true,
            }),
            pedestrians: vec![PedestrianFact {
                ahead_m: 41.0,
                lateral_m: 3.0,
                crossing: true,
            }],
            event: EventKind::LeadEmergencyBrake,
            maneuver: Maneuver::Stop,
            ..SceneFacts::default()
        };
        let z = label_cot(&decision(facts, 20.0, 0.0));
        assert!(z.contains("lead 25 m braking hard"), "{z}");
        assert!(z.contains("pedestrian crossing 40 m"), "{z}");
        assert!(z.contains("move: stop, lead brakes hard"), "{z}");
        assert!(z.contains("risk: headway 1 s, ttc 2 s"), "{z}");
        assert!(z.contains("brake 6 hard"), "{z}");
        assert!(z.contains("plan: come to a stop"), "{z}");
        let words = z.split_whitespace().count();
        assert!((15..60).contains(&words), "{words} words");
    }

    #[test]
    fn mundane_driving_holds_speed() {
        let facts = SceneFacts {
            ego_speed_mps: 14.0,
            ..SceneFacts::default()
        };
        let z = label_cot(&decision(facts, 14.0, 14.0));
        assert!(z.contains("hold 14"), "{z}");
        assert!(z.contains("road clear"), "{z}");
        assert!(z.contains("brake 0"), "{z}");
    }
}
