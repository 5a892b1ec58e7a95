//! A top-down snapshot of a driven scene in the road's Frenet frame (s along the road, d
//! left of its right edge), for replay pictures: every vehicle's box, the pedestrians, the
//! static blockages and the road's layout. Frenet, not world, coordinates: a replay of a
//! 300 m stretch then reads as a straight road whatever its curvature.

use serde::{Deserialize, Serialize};

use super::drive::SceneDriver;

/// A box on the road: centre, length along its heading, width, heading relative to the road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RoadBox {
    pub s: f64,
    pub d: f64,
    pub length: f64,
    pub width: f64,
    pub yaw: f64,
}

/// Another party at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Agent {
    /// As in [`super::Contact::party`]: `vehicle 12`, `pedestrian 0`, `debris 0`.
    pub party: String,
    pub shape: RoadBox,
}

/// Everything on the road at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopDown {
    pub t: f64,
    pub ego: RoadBox,
    pub vehicles: Vec<Agent>,
    pub pedestrians: Vec<Agent>,
    pub obstacles: Vec<Agent>,
}

/// The road's fixed layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadLayout {
    pub lanes: u32,
    pub lane_width: f64,
    /// The on-ramp's extent along s (lane −1), where there is one.
    pub ramp: Option<(f64, f64)>,
    /// Stop lines of the traffic lights and crosswalk positions, s.
    pub stop_lines: Vec<f64>,
    pub crosswalks: Vec<f64>,
}

/// Diameter a pedestrian is drawn with, m (its collision radius is half that).
const PED_SIZE_M: f64 = 0.6;

impl SceneDriver {
    /// The scene at the driver's current time, top-down (module docs).
    pub fn top_down(&self) -> TopDown {
        let w = self.world();
        let shape = |v: &super::agents::Vehicle| RoadBox {
            s: v.s,
            d: v.d,
            length: v.length,
            width: v.width,
            yaw: v.yaw,
        };
        let vehicles = w.vehicles.iter().filter(|v| !v.ego);
        TopDown {
            t: w.t,
            ego: shape(w.ego()),
            vehicles: vehicles
                .map(|v| Agent {
                    party: format!("vehicle {}", v.id),
                    shape: shape(v),
                })
                .collect(),
            pedestrians: (w.peds.iter().enumerate())
                .map(|(i, p)| Agent {
                    party: format!("pedestrian {i}"),
                    shape: RoadBox {
                        s: p.s,
                        d: p.d,
                        length: PED_SIZE_M,
                        width: PED_SIZE_M,
                        yaw: 0.0,
                    },
                })
                .collect(),
            obstacles: (w.obstacles.iter().enumerate())
                .map(|(i, o)| Agent {
                    party: format!("{} {i}", o.kind.as_str()),
                    shape: RoadBox {
                        s: 0.5 * (o.s0 + o.s1),
                        d: 0.5 * (o.d0 + o.d1),
                        length: o.s1 - o.s0,
                        width: o.d1 - o.d0,
                        yaw: 0.0,
                    },
                })
                .collect(),
        }
    }

    /// The road's layout (lanes, ramp, stop lines, crosswalks).
    pub fn road_layout(&self) -> RoadLayout {
        let r = &self.world().road;
        RoadLayout {
            lanes: r.lanes,
            lane_width: r.lane_width,
            ramp: r.ramp.map(|m| (m.s_start, m.s_end)),
            stop_lines: r.lights.iter().map(|l| l.s).collect(),
            crosswalks: r.crosswalks.iter().map(|c| c.s).collect(),
        }
    }
}
