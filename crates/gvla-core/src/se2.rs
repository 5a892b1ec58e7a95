//! SE(2) poses and relative waypoints (Δx, Δy, Δθ in the body frame of x_t), and angle
//! wrapping.

use serde::{Deserialize, Serialize};

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = a.rem_euclid(two_pi);
    if r > std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// A pose in SE(2): position in metres and heading in radians, world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

/// A relative waypoint (Δx, Δy, Δθ) expressed in the body frame of a reference pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Waypoint {
    pub dx: f64,
    pub dy: f64,
    pub dtheta: f64,
}

impl Waypoint {
    pub const ZERO: Waypoint = Waypoint {
        dx: 0.0,
        dy: 0.0,
        dtheta: 0.0,
    };

    pub fn new(dx: f64, dy: f64, dtheta: f64) -> Self {
        Self { dx, dy, dtheta }
    }

    /// Euclidean distance of the positional parts (heading excluded, as in eq. 9).
    pub fn xy_dist(&self, other: &Waypoint) -> f64 {
        (self.dx - other.dx).hypot(self.dy - other.dy)
    }

    pub fn is_finite(&self) -> bool {
        self.dx.is_finite() && self.dy.is_finite() && self.dtheta.is_finite()
    }
}

impl Pose {
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    /// Expresses `self` (world frame) in the body frame of `origin`.
    pub fn relative_to(&self, origin: &Pose) -> Waypoint {
        let (s, c) = origin.theta.sin_cos();
        let ex = self.x - origin.x;
        let ey = self.y - origin.y;
        Waypoint {
            dx: c * ex + s * ey,
            dy: -s * ex + c * ey,
            dtheta: wrap_angle(self.theta - origin.theta),
        }
    }

    /// Maps a waypoint in the body frame of `self` back to the world frame.
    pub fn compose(&self, w: &Waypoint) -> Pose {
        let (s, c) = self.theta.sin_cos();
        Pose {
            x: self.x + c * w.dx - s * w.dy,
            y: self.y + s * w.dx + c * w.dy,
            theta: wrap_angle(self.theta + w.dtheta),
        }
    }

    /// Transforms a world point into this pose's body frame.
    pub fn world_to_body(&self, p: (f64, f64)) -> (f64, f64) {
        let w = Pose::new(p.0, p.1, self.theta).relative_to(self);
        (w.dx, w.dy)
    }

    /// Transforms a body-frame point into the world frame.
    pub fn body_to_world(&self, p: (f64, f64)) -> (f64, f64) {
        let q = self.compose(&Waypoint::new(p.0, p.1, 0.0));
        (q.x, q.y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn world_body_world_round_trip() {
        let origin = Pose::new(12.5, -3.0, 2.7);
        for &(x, y, th) in &[(0.0, 0.0, 0.0), (100.0, 5.0, -3.0), (-7.0, 44.0, 1.2)] {
            let p = Pose::new(x, y, th);
            let w = p.relative_to(&origin);
            let back = origin.compose(&w);
            assert!((back.x - x).abs() < 1e-9 && (back.y - y).abs() < 1e-9);
            assert!(wrap_angle(back.theta - th).abs() < 1e-9);
            let b = origin.world_to_body((x, y));
            let q = origin.body_to_world(b);
            assert!((q.0 - x).abs() < 1e-9 && (q.1 - y).abs() < 1e-9);
        }
    }

    #[test]
    fn body_frame_axes() {
        // Ego facing +y (north): a point to the north is straight ahead, one to the west is on the left.
        let ego = Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let ahead = Pose::new(0.0, 10.0, 0.0).relative_to(&ego);
        assert!((ahead.dx - 10.0).abs() < 1e-12 && ahead.dy.abs() < 1e-12);
        let left = Pose::new(-3.0, 0.0, 0.0).relative_to(&ego);
        assert!((left.dy - 3.0).abs() < 1e-12 && left.dx.abs() < 1e-12);
    }

    #[test]
    fn wrap_angle_range() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
