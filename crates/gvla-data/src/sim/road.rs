//! Road geometry in Frenet coordinates: `s` along the reference line (the right edge of lane
//! 0), `d` to the left of it. Lane `i` is centred at `(i + ½)·w`; an on-ramp is lane −1.

use gvla_core::LightState;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Spacing of the sampled reference line, metres.
const DS: f64 = 1.0;

#[derive(Debug, Clone)]
pub(crate) struct Light {
    /// Stop line position.
    pub s: f64,
    pub state: LightState,
    /// Scene time of the next change (`f64::INFINITY` = never).
    pub next_change: f64,
    pub amber_s: f64,
    pub red_s: f64,
}

impl Light {
    /// Advances the cycle: amber → red → green; green stays until an event turns it.
    pub fn update(&mut self, t: f64) {
        if t < self.next_change {
            return;
        }
        match self.state {
            LightState::Amber => {
                self.state = LightState::Red;
                self.next_change = t + self.red_s;
            }
            LightState::Red => {
                self.state = LightState::Green;
                self.next_change = f64::INFINITY;
            }
            LightState::Green => {
                self.state = LightState::Amber;
                self.next_change = t + self.amber_s;
            }
        }
    }
}

#[derive(Debug, Clone)]
pub(crate) struct Crosswalk {
    pub s: f64,
    /// Half of the striped length along the road.
    pub half_len: f64,
    /// At a signalised intersection (pedestrians cross on the vehicles' red).
    pub signalised: bool,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Ramp {
    pub s_start: f64,
    pub s_end: f64,
}

#[derive(Debug, Clone)]
pub(crate) struct Road {
    x: Vec<f64>,
    y: Vec<f64>,
    h: Vec<f64>,
    k: Vec<f64>,
    pub lanes: u32,
    pub lane_width: f64,
    pub urban: bool,
    pub speed_limit: f64,
    pub lights: Vec<Light>,
    pub crosswalks: Vec<Crosswalk>,
    pub ramp: Option<Ramp>,
}

impl Road {
    /// A road of `length` m with random bends up to `max_k` (1/m).
    pub fn generate(
        rng: &mut ChaCha8Rng,
        length: f64,
        lanes: u32,
        lane_width: f64,
        urban: bool,
        speed_limit: f64,
        max_k: f64,
    ) -> Self {
        let n = (length / DS).ceil() as usize + 1;
        let mut raw = Vec::with_capacity(n);
        while raw.len() < n {
            let seg = rng.random_range(120.0..350.0) / DS;
            let k = if rng.random_bool(0.45) {
                0.0
            } else {
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                sign * rng.random_range(0.3..1.0) * max_k
            };
            raw.extend(std::iter::repeat_n(k, seg as usize));
        }
        raw.truncate(n);
        // Two box filters of 40 m: curvature ramps in like a clothoid, no kinks.
        let k = box_filter(&box_filter(&raw, 20), 20);
        let (mut x, mut y, mut h) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        h[0] = rng.random_range(0.0..std::f64::consts::TAU);
        for i in 1..n {
            let hm = h[i - 1] + 0.5 * k[i - 1] * DS;
            x[i] = x[i - 1] + hm.cos() * DS;
            y[i] = y[i - 1] + hm.sin() * DS;
            h[i] = h[i - 1] + k[i - 1] * DS;
        }
        Self {
            x,
            y,
            h,
            k,
            lanes,
            lane_width,
            urban,
            speed_limit,
            lights: Vec::new(),
            crosswalks: Vec::new(),
            ramp: None,
        }
    }

    pub fn length(&self) -> f64 {
        (self.x.len() - 1) as f64 * DS
    }

    fn sample(&self, s: f64) -> (usize, f64) {
        let u = (s / DS).clamp(0.0, (self.x.len() - 1) as f64);
        let i = (u.floor() as usize).min(self.x.len() - 2);
        (i, u - i as f64)
    }

    /// Reference-line heading at s.
    pub fn heading(&self, s: f64) -> f64 {
        let (i, f) = self.sample(s);
        self.h[i] + f * (self.h[i + 1] - self.h[i])
    }

    pub fn curvature(&self, s: f64) -> f64 {
        let (i, f) = self.sample(s);
        self.k[i] + f * (self.k[i + 1] - self.k[i])
    }

    /// World position of Frenet (s, d).
    pub fn world(&self, s: f64, d: f64) -> (f64, f64) {
        let (i, f) = self.sample(s);
        // Exact arc step from sample i, so positions are smooth between samples.
        let ds = f * DS;
        let hm = self.h[i] + 0.5 * self.k[i] * ds;
        let (bx, by) = (self.x[i] + hm.cos() * ds, self.y[i] + hm.sin() * ds);
        let h = self.heading(s);
        (bx - h.sin() * d, by + h.cos() * d)
    }

    pub fn lane_center(&self, lane: i32) -> f64 {
        (lane as f64 + 0.5) * self.lane_width
    }

    /// Nearest lane to lateral offset d (−1 only where the ramp exists).
    pub fn lane_at(&self, s: f64, d: f64) -> i32 {
        let l = (d / self.lane_width).floor() as i32;
        let lo = if self.ramp_at(s) { -1 } else { 0 };
        l.clamp(lo, self.lanes as i32 - 1)
    }

    pub fn ramp_at(&self, s: f64) -> bool {
        self.ramp.is_some_and(|r| s >= r.s_start && s <= r.s_end)
    }

    pub fn width(&self) -> f64 {
        self.lanes as f64 * self.lane_width
    }
}

fn box_filter(v: &[f64], half: usize) -> Vec<f64> {
    let n = v.len();
    let mut prefix = vec![0.0; n + 1];
    for i in 0..n {
        prefix[i + 1] = prefix[i] + v[i];
    }
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(half);
            let hi = (i + half + 1).min(n);
            (prefix[hi] - prefix[lo]) / (hi - lo) as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn frenet_positions_follow_the_heading() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let road = Road::generate(&mut rng, 1000.0, 3, 3.5, false, 30.0, 1.0 / 300.0);
        for i in 0..990 {
            let s = i as f64 + 0.37;
            let (x0, y0) = road.world(s, 0.0);
            let (x1, y1) = road.world(s + 0.5, 0.0);
            let h = (y1 - y0).atan2(x1 - x0);
            assert!(gvla_core::wrap_angle(h - road.heading(s + 0.25)).abs() < 1e-3);
            assert!(((x1 - x0).hypot(y1 - y0) - 0.5).abs() < 1e-3);
            // d is perpendicular to the left.
            let (xl, yl) = road.world(s, 2.0);
            let (bx, by) = (xl - x0, yl - y0);
            let cross = (x1 - x0) * by - (y1 - y0) * bx;
            assert!(cross > 0.0 && (bx.hypot(by) - 2.0).abs() < 1e-9);
        }
    }
}
