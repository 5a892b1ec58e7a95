//! Privileged scene facts kept with every decision, so later stages (chain-of-thought
//! labelling, reports) can describe the scene without re-simulating it. Distances are
//! metres along the ego lane (positive = ahead), speeds m/s, lateral offsets metres (left +).

use serde::{Deserialize, Serialize};

/// The long-tail event active around a decision (`None` for mundane driving).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    #[default]
    None,
    LeadEmergencyBrake,
    CutIn,
    StalledVehicle,
    Debris,
    PedestrianCrossing,
    LightAmberRed,
    LaneClosureMerge,
    OnRampMerge,
}

impl EventKind {
    pub const ALL: [EventKind; 9] = [
        EventKind::None,
        EventKind::LeadEmergencyBrake,
        EventKind::CutIn,
        EventKind::StalledVehicle,
        EventKind::Debris,
        EventKind::PedestrianCrossing,
        EventKind::LightAmberRed,
        EventKind::LaneClosureMerge,
        EventKind::OnRampMerge,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            EventKind::None => "none",
            EventKind::LeadEmergencyBrake => "lead_emergency_brake",
            EventKind::CutIn => "cut_in",
            EventKind::StalledVehicle => "stalled_vehicle",
            EventKind::Debris => "debris",
            EventKind::PedestrianCrossing => "pedestrian_crossing",
            EventKind::LightAmberRed => "light_amber_red",
            EventKind::LaneClosureMerge => "lane_closure_merge",
            EventKind::OnRampMerge => "on_ramp_merge",
        }
    }
}

/// The expert's manoeuvre at the decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Maneuver {
    #[default]
    KeepLane,
    ChangeLeft,
    ChangeRight,
    SlowDown,
    Stop,
    Yield,
}

impl Maneuver {
    pub const ALL: [Maneuver; 6] = [
        Maneuver::KeepLane,
        Maneuver::ChangeLeft,
        Maneuver::ChangeRight,
        Maneuver::SlowDown,
        Maneuver::Stop,
        Maneuver::Yield,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            Maneuver::KeepLane => "keep_lane",
            Maneuver::ChangeLeft => "change_left",
            Maneuver::ChangeRight => "change_right",
            Maneuver::SlowDown => "slow_down",
            Maneuver::Stop => "stop",
            Maneuver::Yield => "yield",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LightState {
    #[default]
    Green,
    Amber,
    Red,
}

/// The vehicle ahead in the ego lane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct LeadFact {
    pub gap_m: f64,
    pub speed_mps: f64,
    pub braking: bool,
    /// Hard braking beyond normal car-following (emergency stop).
    pub emergency: bool,
}

/// Another road user near the ego (neighbouring lanes, merging traffic).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct AgentFact {
    pub ahead_m: f64,
    pub lateral_m: f64,
    pub speed_mps: f64,
    /// Lane offset relative to the ego lane (-1 right, +1 left, 0 same).
    pub lane_offset: i32,
    pub braking: bool,
    /// Changing into the ego lane right now.
    pub cutting_in: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct LightFact {
    pub state: LightState,
    pub distance_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct PedestrianFact {
    pub ahead_m: f64,
    pub lateral_m: f64,
    /// On or about to enter the carriageway.
    pub crossing: bool,
}

/// A static blockage: a stalled vehicle, debris, or a closed lane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ObstacleFact {
    /// "stalled_vehicle", "debris", "lane_closure".
    pub kind: String,
    pub ahead_m: f64,
    pub lane_offset: i32,
}

/// Everything the expert knew at time t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default)]
pub struct SceneFacts {
    pub ego_speed_mps: f64,
    pub speed_limit_mps: f64,
    /// 0 = rightmost lane.
    pub lane_index: u32,
    pub lane_count: u32,
    /// Signed road curvature ahead, 1/m (left +).
    pub curvature: f64,
    pub urban: bool,
    pub lead: Option<LeadFact>,
    pub neighbours: Vec<AgentFact>,
    pub light: Option<LightFact>,
    pub pedestrians: Vec<PedestrianFact>,
    pub obstacles: Vec<ObstacleFact>,
    pub event: EventKind,
    pub maneuver: Maneuver,
}
