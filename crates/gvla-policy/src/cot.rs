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
}

/// The built-in template labeller.
#[derive(Debug, Clone, Copy, Default)]
pub struct TemplateLabeller;

impl CotLabeller for TemplateLabeller {
    fn name(&self) -> &str {
        "template-v1"
    }

    fn label(&self, d: &Decision) -> String {
        let scene = describe_scene(&d.facts);
        let plan = speed_plan(&d.history, &d.future, 0.25);
        let mv = justify(&d.facts);
        format!("scene: {scene}. move: {mv}. plan: {plan}.")
    }
}

/// The default labeller's chain of thought for one decision.
pub fn label_cot(d: &Decision) -> String {
    TemplateLabeller.label(d)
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
        "{} road, {} lanes, lane {}, speed {} limit {}",
        if f.urban { "urban" } else { "highway" },
        f.lane_count,
        f.lane_index + 1,
        f.ego_speed_mps.max(0.0).round() as i64,
        f.speed_limit_mps.max(0.0).round() as i64,
    )];
    if f.curvature.abs() > 0.002 {
        parts.push(format!(
            "road bends {}",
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
        parts.push(format!("lead {} m ahead {how}", dist5(l.gap_m)));
    }
    if let Some(a) = f.neighbours.iter().find(|a| a.cutting_in) {
        parts.push(format!(
            "car from {} cutting in {} m ahead",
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
            "pedestrian at kerb"
        };
        parts.push(format!("{what} {} m ahead", dist5(p.ahead_m)));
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
            "{what} in {} lane {} m",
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
        EventKind::LeadEmergencyBrake => "the lead brakes hard so the gap closes fast, brake early",
        EventKind::CutIn => "a car cuts into our lane, open the gap and cover the brake",
        EventKind::StalledVehicle => "a stalled car blocks the lane, pass it only with a free lane",
        EventKind::Debris => "debris on the road, steer around it or slow",
        EventKind::PedestrianCrossing => "a pedestrian may cross, give way and be ready to stop",
        EventKind::LightAmberRed => "the light turns red, stop before the line if we can",
        EventKind::LaneClosureMerge => "our lane closes ahead, merge early and smoothly",
        EventKind::OnRampMerge => "traffic merges from the ramp, adjust speed to let it in",
        EventKind::None => match f.maneuver {
            Maneuver::KeepLane => "the road is clear, hold speed and the lane",
            Maneuver::ChangeLeft | Maneuver::ChangeRight => {
                "the target lane is free, change smoothly"
            }
            _ => "keep a safe gap to the traffic ahead",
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
        format!("brake hard to {}", v1.round() as i64)
    } else if dv < -1.0 {
        format!("slow to {}", v1.round() as i64)
    } else if dv > 1.0 {
        format!("speed up to {}", v1.round() as i64)
    } else {
        format!("hold {}", v1.round() as i64)
    };
    let lat = future.last().map_or(0.0, |w| w.dy);
    let lateral = if lat > 1.5 {
        " and move left"
    } else if lat < -1.5 {
        " and move right"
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
        assert!(z.contains("lead 25 m ahead braking hard"), "{z}");
        assert!(z.contains("pedestrian crossing 40 m ahead"), "{z}");
        assert!(z.contains("move: stop, the lead brakes hard"), "{z}");
        assert!(z.contains("plan: come to a stop"), "{z}");
        let words = z.split_whitespace().count();
        assert!((15..80).contains(&words), "{words} words");
    }

    #[test]
    fn mundane_driving_holds_speed() {
        let facts = SceneFacts {
            ego_speed_mps: 14.0,
            ..SceneFacts::default()
        };
        let z = label_cot(&decision(facts, 14.0, 14.0));
        assert!(z.contains("hold 14"), "{z}");
        assert!(z.contains("the road is clear"), "{z}");
    }
}
