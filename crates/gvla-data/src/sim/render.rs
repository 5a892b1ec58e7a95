//! The front-view image o_t: a top-down raster of the road ahead in the ego's body frame
//! (ego at the bottom centre, heading up). Everything the expert reacts to is drawn: lanes
//! and region-specific markings, lights as coloured stop lines, crosswalks, vehicles with
//! brake lights and indicators, pedestrians, obstacles and closures.

use super::agents::ObstacleKind;
use super::world::World;
use crate::canvas::{Canvas, Color};
use crate::{MarkingStyle, RasterConfig};
use gvla_core::{LightState, Pose};
use image::RgbImage;

const ASPHALT: Color = [70, 70, 74];
const GRASS: Color = [46, 84, 46];
const PAVEMENT: Color = [120, 116, 108];
const CAR: Color = [50, 110, 230];
const TRUCK: Color = [140, 90, 210];
const EGO: Color = [250, 250, 250];
const BRAKE: Color = [255, 20, 20];
const TAIL: Color = [120, 20, 20];
const INDICATOR: Color = [255, 170, 0];
const PED: Color = [255, 0, 255];
const DEBRIS: Color = [185, 110, 40];
const HATCH: Color = [225, 50, 50];
const WHITE: Color = [240, 240, 240];

struct View<'a> {
    world: &'a World,
    ego: Pose,
    canvas: Canvas,
    s_lo: f64,
    s_hi: f64,
}

impl View<'_> {
    fn body(&self, s: f64, d: f64) -> (f64, f64) {
        self.ego.world_to_body(self.world.road.world(s, d))
    }

    /// Fills the Frenet rectangle [s0, s1] × [d0, d1] (curved), clipped to the view.
    fn strip(&mut self, s0: f64, s1: f64, d0: f64, d1: f64, c: Color) {
        let (a, b) = (s0.max(self.s_lo), s1.min(self.s_hi));
        let mut s = a;
        while s < b {
            let e = (s + 2.0).min(b);
            let q = [
                self.body(s, d0),
                self.body(e, d0),
                self.body(e, d1),
                self.body(s, d1),
            ];
            self.canvas.fill_convex(&q, c);
            s = e;
        }
    }

    fn dashed(&mut self, s0: f64, s1: f64, d: f64, half: f64, pattern: (f64, f64), c: Color) {
        let (dash, gap) = pattern;
        let period = dash + gap;
        let mut k = (s0.max(self.s_lo) / period).floor() * period;
        while k < s1.min(self.s_hi) {
            self.strip(k.max(s0), (k + dash).min(s1), d - half, d + half, c);
            k += period;
        }
    }

    /// A body-frame box for something at Frenet (s, d) with yaw relative to the road.
    fn frenet_box(&mut self, s: f64, d: f64, yaw: f64, length: f64, width: f64, c: Color) {
        let (bx, by) = self.body(s, d);
        let rel = self.world.road.heading(s) + yaw - self.ego.theta;
        self.canvas.fill_box(bx, by, rel, length, width, c);
    }
}

pub(crate) fn render(world: &World, cfg: &RasterConfig, marks: &MarkingStyle) -> RgbImage {
    let e = world.ego();
    let (x, y) = world.road.world(e.s, e.d);
    let ego = Pose::new(x, y, world.road.heading(e.s) + e.yaw);
    let bg = if world.road.urban { PAVEMENT } else { GRASS };
    let canvas = Canvas::new(
        cfg.width,
        cfg.height,
        cfg.supersample,
        cfg.ahead_m,
        cfg.behind_m,
        cfg.half_width_m,
        bg,
    );
    let reach = cfg.ahead_m.max(cfg.behind_m) + cfg.half_width_m + 5.0;
    let mut v = View {
        world,
        ego,
        canvas,
        s_lo: (e.s - reach).max(0.0),
        s_hi: e.s + reach,
    };
    road_surface(&mut v, marks);
    road_furniture(&mut v);
    obstacles(&mut v, marks);
    vehicles(&mut v);
    for p in &world.peds {
        let (bx, by) = v.body(p.s, p.d);
        v.canvas.fill_disc(bx, by, 0.8, PED);
    }
    v.canvas.finish()
}

fn road_surface(v: &mut View<'_>, m: &MarkingStyle) {
    let road = &v.world.road;
    let (w, lanes, lw) = (road.width(), road.lanes, road.lane_width);
    let (lo, hi) = (v.s_lo, v.s_hi);
    v.strip(lo, hi, -0.6, w + 0.6, ASPHALT);
    if let Some(r) = road.ramp {
        v.strip(r.s_start, r.s_end, -lw, 0.0, ASPHALT);
        v.strip(r.s_end, r.s_end + 30.0, -lw * 0.5, 0.0, ASPHALT);
        v.dashed(r.s_start, r.s_end, 0.0, 0.2, (2.0, 2.0), m.lane_line);
        v.strip(r.s_start, r.s_end, -lw + 0.1, -lw + 0.35, m.right_edge);
    }
    let (ramp_lo, ramp_hi) = road.ramp.map_or((0.0, 0.0), |r| (r.s_start, r.s_end));
    // Right edge (interrupted where the ramp joins).
    v.strip(lo, ramp_lo.max(lo), 0.1, 0.5, m.right_edge);
    v.strip(ramp_hi.max(lo), hi, 0.1, 0.5, m.right_edge);
    if m.double_left_edge {
        v.strip(lo, hi, w - 0.5, w - 0.1, m.left_edge);
        v.strip(lo, hi, w - 1.2, w - 0.8, m.left_edge);
    } else {
        v.strip(lo, hi, w - 0.5, w - 0.1, m.left_edge);
    }
    for i in 1..lanes {
        v.dashed(
            lo,
            hi,
            i as f64 * lw,
            0.22,
            (m.dash_m, m.gap_m),
            m.lane_line,
        );
    }
}

fn road_furniture(v: &mut View<'_>) {
    let road = &v.world.road;
    let w = road.width();
    for c in road.crosswalks.clone() {
        if c.signalised {
            // Signalised: two transverse lines.
            v.strip(c.s - c.half_len, c.s - c.half_len + 0.4, 0.0, w, WHITE);
            v.strip(c.s + c.half_len - 0.4, c.s + c.half_len, 0.0, w, WHITE);
        } else {
            // Zebra: stripes along the road.
            let mut d = 0.3;
            while d < w - 0.3 {
                v.strip(c.s - c.half_len, c.s + c.half_len, d, d + 0.5, WHITE);
                d += 1.0;
            }
        }
    }
    for l in road.lights.clone() {
        let c = match l.state {
            LightState::Green => [40, 220, 60],
            LightState::Amber => [255, 190, 0],
            LightState::Red => [255, 30, 30],
        };
        v.strip(l.s - 0.9, l.s, 0.0, w, c);
        // The signal head beside the road, as a big square.
        v.strip(l.s - 1.0, l.s + 1.0, -2.6, -0.8, c);
    }
}

fn obstacles(v: &mut View<'_>, m: &MarkingStyle) {
    for o in v.world.obstacles.clone() {
        match o.kind {
            ObstacleKind::Debris => v.strip(o.s0, o.s1, o.d0, o.d1, DEBRIS),
            ObstacleKind::StalledVehicle => {
                let (s, d) = (0.5 * (o.s0 + o.s1), 0.5 * (o.d0 + o.d1));
                v.frenet_box(s, d, 0.0, o.s1 - o.s0, o.d1 - o.d0, CAR);
                // Hazard lights: all four corners lit.
                for (ds, dd) in [(0.5, 0.5), (0.5, -0.5), (-0.5, 0.5), (-0.5, -0.5)] {
                    let (cs, cd) = (s + ds * (o.s1 - o.s0 - 0.6), d + dd * (o.d1 - o.d0 - 0.5));
                    v.frenet_box(cs, cd, 0.0, 0.8, 0.6, INDICATOR);
                }
            }
            ObstacleKind::LaneClosure => {
                // Red/white chevrons over the closed lane, works-coloured lines around it.
                let mut s = o.s0;
                let mut red = true;
                while s < o.s1 {
                    let e = (s + 2.0).min(o.s1);
                    v.strip(s, e, o.d0, o.d1, if red { HATCH } else { WHITE });
                    red = !red;
                    s = e;
                }
                v.strip(o.s0 - 30.0, o.s1, o.d0 - 0.25, o.d0, m.works);
                v.strip(o.s0 - 30.0, o.s1, o.d1, o.d1 + 0.25, m.works);
            }
        }
    }
}

fn vehicles(v: &mut View<'_>) {
    let vs = v.world.vehicles.clone();
    for o in vs.iter().rev() {
        let (s, d, yaw) = (o.s, o.d, o.yaw);
        if s < v.s_lo || s > v.s_hi {
            continue;
        }
        let body = if o.ego {
            EGO
        } else if o.truck {
            TRUCK
        } else {
            CAR
        };
        v.frenet_box(s, d, yaw, o.length, o.width, body);
        let rear_depth = if o.emergency() { 1.6 } else { 0.9 };
        let light = if o.braking() { BRAKE } else { TAIL };
        let rs = s - o.length / 2.0 + rear_depth / 2.0;
        v.frenet_box(rs, d, yaw, rear_depth, o.width, light);
        if let Some(lc) = o.lc {
            let side = (lc.to_d - lc.from_d).signum() * (o.width / 2.0 - 0.35);
            v.frenet_box(s + o.length / 2.0 - 0.5, d + side, yaw, 1.0, 0.7, INDICATOR);
            v.frenet_box(s - o.length / 2.0 + 0.5, d + side, yaw, 1.0, 0.7, INDICATOR);
        }
    }
}
