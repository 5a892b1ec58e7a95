//! Pose logs at any rate → poses on the t_s grid → decision windows (history + future).
//!
//! Interpolation is the SE(2) geodesic between neighbouring samples (constant twist), so a
//! vehicle driving an arc at constant speed is reproduced exactly, not along the chord.
//! Headings are unwrapped first so that a log crossing ±π never interpolates the long way.

use crate::{wrap_angle, CoreError, Horizons, Pose, Waypoint};

/// A validated pose log: strictly increasing finite times, finite poses, ≥ 2 samples.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseLog {
    t: Vec<f64>,
    poses: Vec<Pose>,
}

impl PoseLog {
    /// Checks the log once; errors carry the offending sample index (0-based).
    pub fn new(t: Vec<f64>, poses: Vec<Pose>) -> Result<Self, CoreError> {
        if t.len() != poses.len() {
            return Err(CoreError::WrongLength {
                field: "poses",
                expected: t.len(),
                got: poses.len(),
            });
        }
        if t.len() < 2 {
            return Err(CoreError::Log {
                index: t.len(),
                message: "a pose log needs at least 2 samples".into(),
            });
        }
        for (i, (ti, p)) in t.iter().zip(&poses).enumerate() {
            if !(ti.is_finite() && p.x.is_finite() && p.y.is_finite() && p.theta.is_finite()) {
                return Err(CoreError::Log {
                    index: i,
                    message: "non-finite time or pose".into(),
                });
            }
            if i > 0 && *ti <= t[i - 1] {
                return Err(CoreError::Log {
                    index: i,
                    message: format!("time {ti} is not after the previous {}", t[i - 1]),
                });
            }
        }
        let unwrapped = unwrap_angles(&poses.iter().map(|p| p.theta).collect::<Vec<_>>());
        let poses = poses
            .iter()
            .zip(unwrapped)
            .map(|(p, th)| Pose::new(p.x, p.y, th))
            .collect();
        Ok(Self { t, poses })
    }

    pub fn times(&self) -> &[f64] {
        &self.t
    }

    /// Poses with unwrapped (continuous) headings.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    pub fn start(&self) -> f64 {
        self.t[0]
    }

    pub fn end(&self) -> f64 {
        self.t[self.t.len() - 1]
    }

    /// The pose at time `t` (SE(2) geodesic between the neighbouring samples);
    /// `None` outside [start, end].
    pub fn at(&self, t: f64) -> Option<Pose> {
        if !(t >= self.start() && t <= self.end()) {
            return None;
        }
        // First sample strictly after t; the segment is [hi-1, hi].
        let hi = self
            .t
            .partition_point(|&x| x <= t)
            .clamp(1, self.t.len() - 1);
        let (t0, t1) = (self.t[hi - 1], self.t[hi]);
        let alpha = (t - t0) / (t1 - t0);
        Some(se2_interpolate(&self.poses[hi - 1], &self.poses[hi], alpha))
    }

    /// Resamples onto the grid `k·dt` (k integer) inside [start, end]; returns the grid's
    /// first time and the poses.
    pub fn resample(&self, dt: f64) -> Result<(f64, Vec<Pose>), CoreError> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(CoreError::Horizons(format!("dt_s must be > 0, got {dt}")));
        }
        // Tolerate float noise so a log starting at 0.1 + 1e-12 still lands on its grid.
        let k0 = (self.start() / dt - 1e-9).ceil() as i64;
        let k1 = (self.end() / dt + 1e-9).floor() as i64;
        let mut out = Vec::with_capacity((k1 - k0 + 1).max(0) as usize);
        for k in k0..=k1 {
            let t = (k as f64 * dt).clamp(self.start(), self.end());
            if let Some(p) = self.at(t) {
                out.push(p);
            }
        }
        Ok((k0 as f64 * dt, out))
    }
}

/// Unwraps a heading sequence: each step is taken as the wrapped difference to its predecessor.
pub fn unwrap_angles(theta: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(theta.len());
    for (i, &th) in theta.iter().enumerate() {
        if i == 0 {
            out.push(th);
        } else {
            let prev = out[i - 1];
            out.push(prev + wrap_angle(th - prev));
        }
    }
    out
}

/// Geodesic interpolation on SE(2): `a · exp(alpha · log(a⁻¹ b))`. The heading difference is
/// taken from the (unwrapped) headings as given, so `b.theta - a.theta` may exceed π.
pub fn se2_interpolate(a: &Pose, b: &Pose, alpha: f64) -> Pose {
    let rel = b.relative_to(a);
    let dth = b.theta - a.theta;
    // log: translation ρ with V(θ)·ρ = rel.xy.
    let (vs, vc) = v_terms(dth);
    let det = vs * vs + vc * vc;
    let rho = (
        (vs * rel.dx + vc * rel.dy) / det,
        (-vc * rel.dx + vs * rel.dy) / det,
    );
    // exp(alpha ξ): translation V(alpha θ)·(alpha ρ).
    let th = alpha * dth;
    let (ws, wc) = v_terms(th);
    let tx = alpha * (ws * rho.0 - wc * rho.1);
    let ty = alpha * (wc * rho.0 + ws * rho.1);
    let (s, c) = a.theta.sin_cos();
    Pose::new(a.x + c * tx - s * ty, a.y + s * tx + c * ty, a.theta + th)
}

/// (sin θ / θ, (1 − cos θ) / θ), with their Taylor series near 0.
fn v_terms(th: f64) -> (f64, f64) {
    if th.abs() < 1e-6 {
        (1.0 - th * th / 6.0, th / 2.0 - th.powi(3) / 24.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th)
    }
}

/// One decision window on the grid: index into the grid poses, time, H_past history
/// waypoints (index k = u_{t−k|t}) and H future waypoints (index k−1 = u_{t+k|t}).
#[derive(Debug, Clone, PartialEq)]
pub struct DecisionWindow {
    pub grid_index: usize,
    pub t_s: f64,
    pub history: Vec<Waypoint>,
    pub future: Vec<Waypoint>,
}

/// Samples decisions every `stride_s` from a grid of poses spaced `dt_s` (starting at
/// `t0`): the first decision is the earliest one with a full history, the last one the
/// latest with a full future.
pub fn sample_decisions(grid: &[Pose], t0: f64, horizons: &Horizons) -> Vec<DecisionWindow> {
    let past = horizons.past_steps();
    let fut = horizons.future_steps;
    let stride = ((horizons.stride_s / horizons.dt_s).round() as usize).max(1);
    let mut out = Vec::new();
    if grid.len() < past + fut {
        return out;
    }
    let mut i = past - 1;
    while i + fut < grid.len() {
        let origin = grid[i];
        out.push(DecisionWindow {
            grid_index: i,
            t_s: t0 + i as f64 * horizons.dt_s,
            history: (0..past)
                .map(|k| grid[i - k].relative_to(&origin))
                .collect(),
            future: (1..=fut)
                .map(|k| grid[i + k].relative_to(&origin))
                .collect(),
        });
        i += stride;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A circle of radius r driven counter-clockwise at speed v, logged at `hz`.
    fn circle_log(r: f64, v: f64, hz: f64, secs: f64, phase: f64) -> PoseLog {
        let n = (secs * hz).round() as usize + 1;
        let (mut t, mut p) = (Vec::new(), Vec::new());
        for i in 0..n {
            let ti = i as f64 / hz;
            let phi = phase + v / r * ti;
            t.push(ti);
            // Heading logged wrapped, as real logs do.
            p.push(Pose::new(
                r * phi.cos(),
                r * phi.sin(),
                wrap_angle(phi + std::f64::consts::FRAC_PI_2),
            ));
        }
        PoseLog::new(t, p).unwrap()
    }

    #[test]
    fn circle_at_30hz_reproduces_analytic_waypoints() {
        let (r, v) = (20.0, 10.0);
        let log = circle_log(r, v, 30.0, 20.0, 0.3);
        let h = Horizons::default();
        let (t0, grid) = log.resample(h.dt_s).unwrap();
        assert_eq!(grid.len(), 81);
        let windows = sample_decisions(&grid, t0, &h);
        assert_eq!(windows.len(), 13);
        let w = v / r;
        for win in &windows {
            // Analytic: after time τ on a circle, body-frame displacement is
            // (r sin(wτ), r (1 − cos(wτ))), heading change wτ.
            for (k, u) in win.future.iter().enumerate() {
                let tau = (k + 1) as f64 * h.dt_s;
                let (ex, ey) = (r * (w * tau).sin(), r * (1.0 - (w * tau).cos()));
                assert!((u.dx - ex).hypot(u.dy - ey) < 0.01, "future {k}: {u:?}");
                assert!(wrap_angle(u.dtheta - w * tau).abs() < 1e-6);
            }
            for (k, u) in win.history.iter().enumerate() {
                let tau = -(k as f64) * h.dt_s;
                let (ex, ey) = (r * (w * tau).sin(), r * (1.0 - (w * tau).cos()));
                assert!((u.dx - ex).hypot(u.dy - ey) < 0.01, "history {k}: {u:?}");
            }
        }
    }

    #[test]
    fn irregular_log_on_arc_is_exact_between_samples() {
        // 4 Hz with jitter, far coarser than 30 Hz: the geodesic still lies on the arc.
        let (r, v) = (15.0, 12.0);
        let ts: Vec<f64> = (0..40)
            .map(|i| i as f64 * 0.25 + 0.05 * ((i % 3) as f64))
            .collect();
        let poses: Vec<Pose> = ts
            .iter()
            .map(|&t| {
                let phi = v / r * t;
                Pose::new(
                    r * phi.cos(),
                    r * phi.sin(),
                    wrap_angle(phi + std::f64::consts::FRAC_PI_2),
                )
            })
            .collect();
        let log = PoseLog::new(ts, poses).unwrap();
        for i in 0..100 {
            let t = 0.1 + i as f64 * 0.09;
            let p = log.at(t).unwrap();
            let phi = v / r * t;
            assert!(
                (p.x - r * phi.cos()).hypot(p.y - r * phi.sin()) < 1e-6,
                "t={t}"
            );
        }
    }

    #[test]
    fn unwrap_crossing_pi() {
        let th = [3.0, -3.1, -2.9, 3.1];
        let u = unwrap_angles(&th);
        for w in u.windows(2) {
            assert!((w[1] - w[0]).abs() < 1.0, "{u:?}");
        }
    }

    #[test]
    fn bad_logs_name_the_sample() {
        let p = Pose::default();
        let err = PoseLog::new(vec![0.0, 1.0, 1.0], vec![p; 3]).unwrap_err();
        assert!(matches!(err, CoreError::Log { index: 2, .. }), "{err}");
        let err = PoseLog::new(vec![0.0, f64::NAN], vec![p; 2]).unwrap_err();
        assert!(matches!(err, CoreError::Log { index: 1, .. }), "{err}");
    }
}
