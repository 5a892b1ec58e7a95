//! Road users: vehicles driven by IDM (Treiber et al.) with lane changes, pedestrians, and
//! static obstacles, all in the road's Frenet frame.

/// Physical braking limit of every vehicle, m/s².
pub(crate) const MAX_DECEL: f64 = 9.0;

/// Intelligent Driver Model parameters.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Idm {
    /// Desired speed, m/s.
    pub v0: f64,
    /// Time headway, s.
    pub t: f64,
    /// Jam distance, m.
    pub s0: f64,
    /// Maximum acceleration, m/s².
    pub a: f64,
    /// Comfortable deceleration, m/s².
    pub b: f64,
}

impl Idm {
    /// Acceleration behind a leader at bumper gap `gap` driving at `v_lead`
    /// (`None` = free road).
    pub fn accel(&self, v: f64, v0: f64, lead: Option<(f64, f64)>) -> f64 {
        let free = 1.0 - (v / v0.max(0.1)).powi(4);
        let inter = match lead {
            Some((gap, v_lead)) => {
                let dv = v - v_lead;
                let s_star =
                    self.s0 + (v * self.t + v * dv / (2.0 * (self.a * self.b).sqrt())).max(0.0);
                (s_star / gap.max(0.05)).powi(2)
            }
            None => 0.0,
        };
        (self.a * (free - inter)).max(-MAX_DECEL)
    }
}

/// A lane change in progress: lateral offset follows a quintic smoothstep.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LaneChange {
    pub from_d: f64,
    pub to_d: f64,
    /// Progress in [0, 1].
    pub progress: f64,
    pub duration: f64,
}

/// What limited a vehicle's acceleration in the last step (used to label the expert).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) enum Constraint {
    #[default]
    Free,
    Vehicle,
    Obstacle,
    Light,
    Crosswalk,
    Pedestrian,
    /// A vehicle merging or cutting into the lane.
    Merger,
    RampEnd,
}

#[derive(Debug, Clone)]
pub(crate) struct Vehicle {
    pub id: u32,
    pub s: f64,
    pub d: f64,
    pub v: f64,
    pub a: f64,
    pub length: f64,
    pub width: f64,
    /// Lane it is in, or changing into.
    pub lane: i32,
    pub lc: Option<LaneChange>,
    pub idm: Idm,
    pub politeness: f64,
    pub truck: bool,
    pub ego: bool,
    /// Scene time the last lane change ended.
    pub last_lc: f64,
    /// Light index and whether it decided to go through on amber.
    pub light_decision: Option<(usize, bool)>,
    /// Forced deceleration (emergency-braking event), m/s², and the speed to brake down to.
    pub forced_brake: Option<(f64, f64)>,
    pub lat_v: f64,
    /// Heading relative to the road, kept while standing.
    pub yaw: f64,
    pub constraint: Constraint,
    /// Forced to change into `lane` (cut-in event): skips MOBIL's safety check.
    pub cutting_in: bool,
}

impl Vehicle {
    pub fn braking(&self) -> bool {
        self.a < -1.0 || (self.v < 0.3 && self.a <= 0.0)
    }

    pub fn emergency(&self) -> bool {
        self.forced_brake.is_some() || self.a < -5.0
    }

    /// Lateral interval the vehicle occupies or is moving into.
    pub fn band(&self, lane_width: f64) -> (f64, f64) {
        let target = (self.lane as f64 + 0.5) * lane_width;
        // A yawed box reaches further sideways than its width.
        let half = self.width / 2.0 * self.yaw.cos() + self.length / 2.0 * self.yaw.sin().abs();
        (self.d.min(target) - half, self.d.max(target) + half)
    }

    pub fn rear(&self) -> f64 {
        self.s - self.length / 2.0
    }

    pub fn front(&self) -> f64 {
        self.s + self.length / 2.0
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ObstacleKind {
    StalledVehicle,
    Debris,
    LaneClosure,
}

impl ObstacleKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            ObstacleKind::StalledVehicle => "stalled_vehicle",
            ObstacleKind::Debris => "debris",
            ObstacleKind::LaneClosure => "lane_closure",
        }
    }
}

/// A static blockage, an axis-aligned box in (s, d).
#[derive(Debug, Clone)]
pub(crate) struct Obstacle {
    pub kind: ObstacleKind,
    pub s0: f64,
    pub s1: f64,
    pub d0: f64,
    pub d1: f64,
    pub lane: i32,
}

#[derive(Debug, Clone)]
pub(crate) struct Pedestrian {
    pub s: f64,
    pub d: f64,
    /// Lateral walking speed (signed), m/s; 0 while waiting.
    pub vd: f64,
    /// Longitudinal walking speed (sidewalk strollers), m/s.
    pub vs: f64,
    /// Walking across the carriageway, or standing at the kerb about to.
    pub crossing: bool,
    /// Scene time at which a waiting pedestrian steps out (`None` = not scheduled).
    pub step_out: Option<f64>,
    pub walk_speed: f64,
    /// The lateral offset where the crossing ends.
    pub target_d: f64,
}

pub(crate) const PED_RADIUS: f64 = 0.35;

/// Largest heading relative to the road during a lane change (slow vehicles change slowly).
pub(crate) const MAX_LC_YAW: f64 = 0.2;

/// Quintic smoothstep and its derivative.
pub(crate) fn smoothstep(p: f64) -> (f64, f64) {
    let p = p.clamp(0.0, 1.0);
    let v = p * p * p * (10.0 - 15.0 * p + 6.0 * p * p);
    let dv = 30.0 * p * p * (1.0 - p) * (1.0 - p);
    (v, dv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_free_road_equilibrium_and_emergency() {
        let p = Idm {
            v0: 30.0,
            t: 1.5,
            s0: 2.0,
            a: 1.4,
            b: 2.0,
        };
        // Free road: accelerates below v0, zero at v0.
        assert!(p.accel(10.0, 30.0, None) > 1.3);
        assert!(p.accel(30.0, 30.0, None).abs() < 1e-12);
        // Equilibrium gap s* = s0 + vT behind a leader at the same speed: a ≈ −a·(v/v0)^4.
        let v = 20.0;
        let a = p.accel(v, 30.0, Some((2.0 + v * 1.5, v)));
        assert!(
            (a - (1.4 * (1.0 - (v / 30.0f64).powi(4)) - 1.4)).abs() < 1e-9,
            "{a}"
        );
        // Closing fast on a stopped obstacle: brakes at the physical limit.
        assert_eq!(p.accel(30.0, 30.0, Some((5.0, 0.0))), -MAX_DECEL);
    }

    #[test]
    fn smoothstep_ends_and_slope() {
        assert_eq!(smoothstep(0.0), (0.0, 0.0));
        let (v, dv) = smoothstep(1.0);
        assert!((v - 1.0).abs() < 1e-12 && dv.abs() < 1e-12);
        let (v, dv) = smoothstep(0.5);
        assert!((v - 0.5).abs() < 1e-12 && (dv - 1.875).abs() < 1e-12);
    }
}
