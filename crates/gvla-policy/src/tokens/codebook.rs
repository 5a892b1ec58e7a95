//! Waypoint tokens. Each future step k is one token: the joint bin of the positional
//! second difference p_k − 2·p_{k−1} + p_{k−2} (an acceleration × t_s²), quantised with
//! error feedback against the positions reconstructed so far, so the quantisation error
//! never accumulates: every reconstructed position is within half a bin of the truth on
//! each axis unless a bin range clips. p_0 = 0 (u_{t|t}) and p_{−1} = u_{t−1|t} come from
//! the history. Heading is reconstructed from the direction of motion.

use gvla_core::Waypoint;
use serde::{Deserialize, Serialize};

/// The bin grid; saved as `codebook.json` beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Codebook {
    /// Bin width of the second difference per axis, metres.
    pub step_x: f64,
    pub step_y: f64,
    /// Bins per axis are `-half_x..=half_x` (and y likewise).
    pub half_x: i32,
    pub half_y: i32,
}

impl Default for Codebook {
    fn default() -> Self {
        // ±0.6 m per step² in x (≈ ±9.6 m/s²), ±0.25 m in y (≈ ±4 m/s² lateral).
        Self {
            step_x: 0.05,
            step_y: 0.05,
            half_x: 12,
            half_y: 5,
        }
    }
}

impl Codebook {
    /// Grid sized to cover the 0.1–99.9 % range of the data's second differences
    /// (clipped cases still track through error feedback).
    pub fn fit<'a>(
        step: f64,
        trajectories: impl Iterator<Item = (&'a [Waypoint], &'a [Waypoint])>,
    ) -> Self {
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for (history, future) in trajectories {
            let mut prev2 = history.get(1).map_or((0.0, 0.0), |w| (w.dx, w.dy));
            let mut prev = (0.0, 0.0);
            for w in future {
                xs.push(w.dx - 2.0 * prev.0 + prev2.0);
                ys.push(w.dy - 2.0 * prev.1 + prev2.1);
                prev2 = prev;
                prev = (w.dx, w.dy);
            }
        }
        let half = |v: &[f64], cap: i32| {
            let lo = gvla_core::percentile(v, 0.1).unwrap_or(0.0).abs();
            let hi = gvla_core::percentile(v, 99.9).unwrap_or(0.0).abs();
            ((lo.max(hi) / step).ceil() as i32).clamp(2, cap)
        };
        Self {
            step_x: step,
            step_y: step,
            half_x: half(&xs, 40),
            half_y: half(&ys, 20),
        }
    }

    fn ny(&self) -> usize {
        (2 * self.half_y + 1) as usize
    }

    pub fn len(&self) -> usize {
        (2 * self.half_x + 1) as usize * self.ny()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn code(&self, ix: i32, iy: i32) -> u32 {
        ((ix + self.half_x) as usize * self.ny() + (iy + self.half_y) as usize) as u32
    }

    fn bins(&self, code: u32) -> Option<(i32, i32)> {
        if code as usize >= self.len() {
            return None;
        }
        let ny = self.ny() as u32;
        Some((
            (code / ny) as i32 - self.half_x,
            (code % ny) as i32 - self.half_y,
        ))
    }

    /// Codes for a future trajectory given the history (index 1 = u_{t−1|t}).
    pub fn encode(&self, history: &[Waypoint], future: &[Waypoint]) -> Vec<u32> {
        let mut dec = self.decoder(history);
        future
            .iter()
            .map(|w| {
                let (px, py) = dec.predicted();
                let ix =
                    (((w.dx - px) / self.step_x).round() as i32).clamp(-self.half_x, self.half_x);
                let iy =
                    (((w.dy - py) / self.step_y).round() as i32).clamp(-self.half_y, self.half_y);
                let c = self.code(ix, iy);
                dec.push_bins(ix, iy);
                c
            })
            .collect()
    }

    /// An incremental decoder (used token by token during generation).
    pub fn decoder(&self, history: &[Waypoint]) -> CodeDecoder {
        let prev2 = history.get(1).map_or((0.0, 0.0), |w| (w.dx, w.dy));
        CodeDecoder {
            book: self.clone(),
            prev2,
            prev: (0.0, 0.0),
            heading: 0.0,
            out: Vec::new(),
        }
    }

    /// Decodes a full code sequence; `None` if a code is out of range.
    pub fn decode(&self, history: &[Waypoint], codes: &[u32]) -> Option<Vec<Waypoint>> {
        let mut d = self.decoder(history);
        for &c in codes {
            d.push(c)?;
        }
        Some(d.finish())
    }
}

/// The heading at `to` after moving from `from`: the direction of motion, held at `prev`
/// when (nearly) stopped. The one heading rule of every reconstructed plan (the codebook
/// decoder, the latent tier's parallel readout).
pub(crate) fn heading_of_motion(prev: f64, from: (f64, f64), to: (f64, f64)) -> f64 {
    let (mx, my) = (to.0 - from.0, to.1 - from.1);
    if mx.hypot(my) > 0.05 {
        my.atan2(mx)
    } else {
        prev
    }
}

/// Reconstructs waypoints from codes one at a time.
#[derive(Debug, Clone)]
pub struct CodeDecoder {
    book: Codebook,
    prev2: (f64, f64),
    prev: (f64, f64),
    heading: f64,
    out: Vec<Waypoint>,
}

impl CodeDecoder {
    fn predicted(&self) -> (f64, f64) {
        (
            2.0 * self.prev.0 - self.prev2.0,
            2.0 * self.prev.1 - self.prev2.1,
        )
    }

    fn push_bins(&mut self, ix: i32, iy: i32) {
        let (px, py) = self.predicted();
        let p = (
            px + ix as f64 * self.book.step_x,
            py + iy as f64 * self.book.step_y,
        );
        self.heading = heading_of_motion(self.heading, self.prev, p);
        self.out.push(Waypoint::new(p.0, p.1, self.heading));
        self.prev2 = self.prev;
        self.prev = p;
    }

    /// Appends one code; `None` if it is not a valid code.
    pub fn push(&mut self, code: u32) -> Option<()> {
        let (ix, iy) = self.book.bins(code)?;
        self.push_bins(ix, iy);
        Some(())
    }

    pub fn finish(self) -> Vec<Waypoint> {
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A braking, curving, lane-changing trajectory family.
    fn synthetic(seed: u64) -> (Vec<Waypoint>, Vec<Waypoint>) {
        let v0 = 5.0 + (seed % 25) as f64;
        let a = -((seed % 7) as f64);
        let kappa = ((seed % 11) as f64 - 5.0) * 0.0005;
        let dt = 0.25;
        let pos = |t: f64| {
            let s = if v0 + a * t > 0.0 {
                v0 * t + 0.5 * a * t * t
            } else {
                v0 * v0 / (2.0 * -a)
            };
            let th = kappa * s;
            (s * th.cos(), s * th.sin() + 0.3 * (t * 1.3).sin(), th)
        };
        let history = (0..9)
            .map(|k| {
                let t = -(k as f64) * dt;
                let s = v0 * t;
                Waypoint::new(s, 0.0, 0.0)
            })
            .collect();
        let future = (1..=24)
            .map(|k| {
                let (x, y, th) = pos(k as f64 * dt);
                Waypoint::new(x, y, th)
            })
            .collect();
        (history, future)
    }

    #[test]
    fn quantisation_error_is_below_five_centimetres() {
        let n = 200;
        let data: Vec<_> = (0..n).map(synthetic).collect();
        let book = Codebook::fit(0.05, data.iter().map(|(h, f)| (h.as_slice(), f.as_slice())));
        let mut total = 0.0;
        for (s, (h, f)) in data.iter().enumerate() {
            let (h, f) = (h.clone(), f.clone());
            let codes = book.encode(&h, &f);
            assert_eq!(codes.len(), 24);
            let back = book.decode(&h, &codes).unwrap();
            let ade = gvla_core::ade(&back, &f).unwrap();
            // Per position within half a bin on both axes while no bin clips.
            assert!(ade < 0.05, "seed {s}: ade {ade}");
            total += ade;
        }
        assert!(total / (n as f64) < 0.03);
    }

    #[test]
    fn fitted_grid_covers_data_and_rejects_bad_codes() {
        let data: Vec<_> = (0..100).map(synthetic).collect();
        let book = Codebook::fit(0.05, data.iter().map(|(h, f)| (h.as_slice(), f.as_slice())));
        assert!(book.half_x >= 2 && book.half_y >= 2);
        assert!(book.decode(&data[0].0, &[book.len() as u32]).is_none());
        let json = serde_json::to_string(&book).unwrap();
        let back: Codebook = serde_json::from_str(&json).unwrap();
        assert_eq!(back, book);
    }
}
