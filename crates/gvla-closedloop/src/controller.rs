//! The tracking controller that turns a plan (H timed waypoints) into the ego's commands.
//!
//! * **Plan in the world frame.** The waypoints u_{t+k|t} are composed with the ego's pose
//!   at the decision time t, giving poses p_k at times t + k·t_s (p_0 = the decision pose).
//!   Past the horizon the plan is extended along its final heading at its final speed.
//! * **Speed profile.** The reference speed at time τ is the plan's segment speed
//!   |p_{k+1} − p_k| / t_s, linearly interpolated between segment mid-times; the
//!   feed-forward acceleration is its slope. The command is
//!   a = a_ff + k_v (v_ref − v) + k_p e_s, with e_s the along-heading distance from the ego
//!   to the reference point p(τ) (clipped to ±`max_along_error_m`), so the ego keeps the
//!   plan's timing, not only its speeds.
//! * **Steering: pure pursuit.** The target is the point of the plan's polyline a look-ahead
//!   L = clamp(`lookahead_s`·v, `lookahead_min_m`, `lookahead_max_m`) beyond the polyline
//!   point nearest the ego; the commanded path curvature is κ = 2·y_b / (x_b² + y_b²), with
//!   (x_b, y_b) the target in the ego's body frame.
//! * **Actuator limits.** Acceleration in [−`max_brake_mps2`, `max_accel_mps2`], its rate
//!   within ±`max_jerk_mps3`; |κ| ≤ `max_curvature` and ≤ `max_lat_accel_mps2` / v², its
//!   rate within ±`max_curvature_rate` per second (the steering-rate limit).

use gvla_core::{Pose, Waypoint};
use gvla_data::{EgoCommand, EgoState};
use serde::{Deserialize, Serialize};

use crate::ClosedLoopError;

/// Gains and actuator limits of the tracking controller (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    pub lookahead_s: f64,
    pub lookahead_min_m: f64,
    pub lookahead_max_m: f64,
    /// Speed-error gain k_v, 1/s.
    pub k_speed: f64,
    /// Along-track position gain k_p, 1/s².
    pub k_position: f64,
    pub max_along_error_m: f64,
    pub max_accel_mps2: f64,
    pub max_brake_mps2: f64,
    pub max_jerk_mps3: f64,
    pub max_curvature: f64,
    pub max_curvature_rate: f64,
    pub max_lat_accel_mps2: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            lookahead_s: 0.8,
            lookahead_min_m: 4.0,
            lookahead_max_m: 40.0,
            k_speed: 2.0,
            k_position: 1.0,
            max_along_error_m: 5.0,
            max_accel_mps2: 3.0,
            // The simulator's physical braking limit.
            max_brake_mps2: 9.0,
            // Brakes build up to full force in about 0.3 s.
            max_jerk_mps3: 30.0,
            max_curvature: 0.2,
            max_curvature_rate: 0.3,
            max_lat_accel_mps2: 6.0,
        }
    }
}

impl ControllerConfig {
    /// Every gain and limit finite and positive.
    pub fn validate(&self) -> Result<(), ClosedLoopError> {
        let all = [
            ("lookahead_s", self.lookahead_s),
            ("lookahead_min_m", self.lookahead_min_m),
            ("lookahead_max_m", self.lookahead_max_m),
            ("k_speed", self.k_speed),
            ("k_position", self.k_position),
            ("max_along_error_m", self.max_along_error_m),
            ("max_accel_mps2", self.max_accel_mps2),
            ("max_brake_mps2", self.max_brake_mps2),
            ("max_jerk_mps3", self.max_jerk_mps3),
            ("max_curvature", self.max_curvature),
            ("max_curvature_rate", self.max_curvature_rate),
            ("max_lat_accel_mps2", self.max_lat_accel_mps2),
        ];
        for (name, x) in all {
            if !(x.is_finite() && x > 0.0) {
                return Err(ClosedLoopError::Config(format!(
                    "controller.{name} must be finite and > 0, got {x}"
                )));
            }
        }
        if self.lookahead_min_m > self.lookahead_max_m {
            return Err(ClosedLoopError::Config(
                "controller.lookahead_min_m exceeds lookahead_max_m".into(),
            ));
        }
        Ok(())
    }
}

/// A plan in the world frame: poses at t0 + k·dt, k = 0..=H (index 0: the decision pose).
#[derive(Debug, Clone, PartialEq)]
pub struct TimedPlan {
    pub t0: f64,
    pub dt: f64,
    pub poses: Vec<Pose>,
}

impl TimedPlan {
    /// Composes `waypoints` (body frame of `origin`, the pose at `t0`) into the world frame;
    /// refuses an empty or non-finite plan.
    pub fn new(
        origin: Pose,
        t0: f64,
        dt: f64,
        waypoints: &[Waypoint],
    ) -> Result<Self, ClosedLoopError> {
        if waypoints.is_empty() {
            return Err(ClosedLoopError::Plan(
                "a plan needs at least one waypoint".into(),
            ));
        }
        if let Some(k) = waypoints.iter().position(|w| !w.is_finite()) {
            return Err(ClosedLoopError::Plan(format!("waypoint {k} is not finite")));
        }
        let mut poses = vec![origin];
        poses.extend(waypoints.iter().map(|w| origin.compose(w)));
        Ok(Self { t0, dt, poses })
    }

    fn h(&self) -> usize {
        self.poses.len() - 1
    }

    fn seg_speed(&self, k: usize) -> f64 {
        let (a, b) = (self.poses[k], self.poses[k + 1]);
        (b.x - a.x).hypot(b.y - a.y) / self.dt
    }

    /// Reference speed and its slope at time `t` (segment speeds at their mid-times).
    fn speed_at(&self, t: f64) -> (f64, f64) {
        let h = self.h();
        let u = (t - self.t0) / self.dt - 0.5;
        if u <= 0.0 {
            return (self.seg_speed(0), 0.0);
        }
        if u >= (h - 1) as f64 {
            return (self.seg_speed(h - 1), 0.0);
        }
        let k = u.floor() as usize;
        let f = u - k as f64;
        let (v0, v1) = (self.seg_speed(k), self.seg_speed(k + 1));
        (v0 + f * (v1 - v0), (v1 - v0) / self.dt)
    }

    /// The plan's position at time `t` (linear between waypoints, extended past the end).
    fn point_at(&self, t: f64) -> (f64, f64) {
        let h = self.h();
        let u = ((t - self.t0) / self.dt).max(0.0);
        if u >= h as f64 {
            let last = self.poses[h];
            let ext = (u - h as f64) * self.dt * self.seg_speed(h - 1);
            return (
                last.x + ext * last.theta.cos(),
                last.y + ext * last.theta.sin(),
            );
        }
        let k = u.floor() as usize;
        let f = u - k as f64;
        let (a, b) = (self.poses[k], self.poses[k + 1]);
        (a.x + f * (b.x - a.x), a.y + f * (b.y - a.y))
    }

    /// The pure-pursuit target: `lookahead` m along the polyline beyond its point nearest
    /// to `p` (the polyline is extended straight along the final heading).
    fn pursuit_target(&self, p: (f64, f64), lookahead: f64) -> (f64, f64) {
        let last = self.poses[self.h()];
        let mut pts: Vec<(f64, f64)> = self.poses.iter().map(|q| (q.x, q.y)).collect();
        let reach = lookahead + 10.0;
        pts.push((
            last.x + reach * last.theta.cos(),
            last.y + reach * last.theta.sin(),
        ));
        // Nearest point: segment index and the fraction along it.
        let mut best = (f64::INFINITY, 0usize, 0.0);
        for k in 0..pts.len() - 1 {
            let (a, b) = (pts[k], pts[k + 1]);
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let len2 = dx * dx + dy * dy;
            let f = if len2 > 1e-12 {
                (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let q = (a.0 + f * dx, a.1 + f * dy);
            let d2 = (q.0 - p.0).powi(2) + (q.1 - p.1).powi(2);
            if d2 < best.0 {
                best = (d2, k, f);
            }
        }
        let (_, mut k, f) = best;
        let (a, b) = (pts[k], pts[k + 1]);
        let mut from = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
        let mut left = lookahead;
        loop {
            let to = pts[k + 1];
            let seg = (to.0 - from.0).hypot(to.1 - from.1);
            if seg >= left || k + 2 >= pts.len() {
                let f = if seg > 1e-12 {
                    (left / seg).min(1.0)
                } else {
                    0.0
                };
                return (from.0 + f * (to.0 - from.0), from.1 + f * (to.1 - from.1));
            }
            left -= seg;
            from = to;
            k += 1;
        }
    }
}

/// The controller's state between steps: the last commands, for the rate limits.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControllerConfig,
    accel: f64,
    curvature: f64,
}

impl Controller {
    /// Starts from the ego's current acceleration and path curvature (taking over from the
    /// expert without a jump).
    pub fn new(cfg: ControllerConfig, accel: f64, curvature: f64) -> Self {
        Self {
            cfg,
            accel,
            curvature,
        }
    }

    /// The command for the step starting at time `t` from state `ego`, tracking `plan`.
    pub fn command(&mut self, plan: &TimedPlan, ego: &EgoState, t: f64, dt: f64) -> EgoCommand {
        let c = &self.cfg;
        let p = (ego.pose.x, ego.pose.y);
        let (sn, cs) = ego.pose.theta.sin_cos();
        // Longitudinal: speed profile with feed-forward and along-track position feedback.
        // Position error at the same instant (a reference taken one step ahead would read
        // the step's own travel as an error and bias the speed up); the speed target at
        // the middle of the step.
        let (v_ref, a_ff) = plan.speed_at(t + 0.5 * dt);
        let r = plan.point_at(t);
        let along =
            ((r.0 - p.0) * cs + (r.1 - p.1) * sn).clamp(-c.max_along_error_m, c.max_along_error_m);
        let want = a_ff + c.k_speed * (v_ref - ego.v) + c.k_position * along;
        let want = want.clamp(-c.max_brake_mps2, c.max_accel_mps2);
        let step = c.max_jerk_mps3 * dt;
        self.accel = want.clamp(self.accel - step, self.accel + step);
        // Lateral: pure pursuit on the plan's path.
        let look = (c.lookahead_s * ego.v).clamp(c.lookahead_min_m, c.lookahead_max_m);
        let target = plan.pursuit_target(p, look);
        let (xb, yb) = ego.pose.world_to_body(target);
        let l2 = (xb * xb + yb * yb).max(1e-6);
        let cap = c
            .max_curvature
            .min(c.max_lat_accel_mps2 / ego.v.max(0.1).powi(2));
        let want = (2.0 * yb / l2).clamp(-cap, cap);
        let step = c.max_curvature_rate * dt;
        self.curvature = want.clamp(self.curvature - step, self.curvature + step);
        EgoCommand {
            accel_mps2: self.accel,
            curvature: self.curvature,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(v: f64, n: usize) -> Vec<Waypoint> {
        (1..=n)
            .map(|k| Waypoint::new(v * 0.25 * k as f64, 0.0, 0.0))
            .collect()
    }

    #[test]
    fn plan_speed_and_extension() {
        let plan =
            TimedPlan::new(Pose::new(0.0, 0.0, 0.0), 1.0, 0.25, &straight(10.0, 24)).unwrap();
        let (v, a) = plan.speed_at(2.0);
        assert!((v - 10.0).abs() < 1e-9 && a.abs() < 1e-9);
        // 1 s past the 6 s horizon: 70 m at 10 m/s.
        let p = plan.point_at(8.0);
        assert!((p.0 - 70.0).abs() < 1e-9 && p.1.abs() < 1e-9);
        let t = plan.pursuit_target((5.0, 1.0), 10.0);
        assert!((t.0 - 15.0).abs() < 1e-9 && t.1.abs() < 1e-9);
        assert!(TimedPlan::new(Pose::default(), 0.0, 0.25, &[]).is_err());
        let bad = [Waypoint::new(f64::NAN, 0.0, 0.0)];
        assert!(TimedPlan::new(Pose::default(), 0.0, 0.25, &bad).is_err());
    }

    #[test]
    fn limits_hold_on_a_stop_plan() {
        let cfg = ControllerConfig::default();
        let mut c = Controller::new(cfg.clone(), 0.0, 0.0);
        let plan = TimedPlan::new(Pose::default(), 0.0, 0.25, &[Waypoint::ZERO; 24]).unwrap();
        let ego = EgoState {
            pose: Pose::default(),
            v: 20.0,
            a: 0.0,
            s: 0.0,
            d: 0.0,
        };
        let dt = 1.0 / 30.0;
        let first = c.command(&plan, &ego, 0.0, dt);
        assert!((first.accel_mps2 + cfg.max_jerk_mps3 * dt).abs() < 1e-9);
        for _ in 0..30 {
            let cmd = c.command(&plan, &ego, 0.0, dt);
            assert!(cmd.accel_mps2 >= -cfg.max_brake_mps2 - 1e-12);
        }
        assert!((c.accel + cfg.max_brake_mps2).abs() < 1e-9);
    }
}
