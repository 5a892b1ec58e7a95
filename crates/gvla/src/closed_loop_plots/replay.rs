//! The top-down replay: one scene under π_b only (top) and the governor (bottom), in the
//! road's Frenet frame (s along the road, d left of its right edge; the lateral scale is
//! stretched so lanes stay readable). Each panel shows the carriageway and its lanes, the
//! other parties' paths and their boxes every 2 s, the ego's path with its box every 2 s,
//! where a slow call was requested, and the ego's at-fault collisions.

use anyhow::{anyhow, Result};
use gvla_closedloop::{metrics::at_fault, ReplayRun, ReplayScene, Tier};
use gvla_data::{RoadBox, RoadLayout, TopDown};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;

const SIZE: (u32, u32) = (1500, 820);
/// Seconds between two drawn boxes of the same party.
const BOX_EVERY_S: f64 = 2.0;
const EGO: [RGBColor; 2] = [RGBColor(30, 110, 220), RGBColor(230, 120, 20)];
const OTHER: RGBColor = RGBColor(90, 90, 90);
const HIT: RGBColor = RGBColor(220, 30, 30);

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn corners(b: &RoadBox) -> Vec<(f64, f64)> {
    let (sn, cs) = b.yaw.sin_cos();
    [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
        .iter()
        .map(|(a, c)| {
            let (x, y) = (a * b.length / 2.0, c * b.width / 2.0);
            (b.s + cs * x - sn * y, b.d + sn * x + cs * y)
        })
        .collect()
}

/// Whether `f` is (within half a frame) a multiple of [`BOX_EVERY_S`].
fn box_time(f: &TopDown) -> bool {
    let r = f.t / BOX_EVERY_S;
    (r - r.round()).abs() * BOX_EVERY_S < 0.05
}

/// The s and d extent every panel shares: the ego's whole path (also where it left the
/// road) and the carriageway.
fn extent(scene: &ReplayScene, layout: &RoadLayout) -> ((f64, f64), (f64, f64)) {
    let ego = scene
        .runs
        .iter()
        .flat_map(|r| r.run.frames.iter().map(|f| f.ego));
    let inf = f64::INFINITY;
    let (s0, s1, d0, d1) = ego.fold((inf, -inf, inf, -inf), |(a, b, c, d), e| {
        (a.min(e.s), b.max(e.s), c.min(e.d), d.max(e.d))
    });
    let (s0, s1) = if s0.is_finite() {
        (s0, s1)
    } else {
        (0.0, 100.0)
    };
    let width = f64::from(layout.lanes) * layout.lane_width;
    let right = if layout.ramp.is_some() {
        -layout.lane_width
    } else {
        0.0
    };
    let (d0, d1) = if d0.is_finite() {
        (d0.min(right), d1.max(width))
    } else {
        (right, width)
    };
    ((s0 - 15.0, s1 + 40.0), (d0 - 2.5, d1 + 2.5))
}

fn road<DB: DrawingBackend>(ch: &mut Chart<'_, DB>, l: &RoadLayout, s: (f64, f64)) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the road: {e}");
    let width = f64::from(l.lanes) * l.lane_width;
    let tarmac = RGBColor(225, 225, 225).filled();
    ch.draw_series([Rectangle::new([(s.0, 0.0), (s.1, width)], tarmac)])
        .map_err(e)?;
    if let Some((a, b)) = l.ramp {
        let ramp = [(a, -l.lane_width), (b, 0.0)];
        ch.draw_series([Rectangle::new(ramp, RGBColor(235, 235, 210).filled())])
            .map_err(e)?;
    }
    for k in 0..=l.lanes {
        let d = f64::from(k) * l.lane_width;
        let style = if k == 0 || k == l.lanes {
            BLACK.stroke_width(2)
        } else {
            WHITE.stroke_width(2)
        };
        ch.draw_series(LineSeries::new([(s.0, d), (s.1, d)], style))
            .map_err(e)?;
    }
    for &x in &l.crosswalks {
        let band = [(x - 2.0, 0.0), (x + 2.0, width)];
        ch.draw_series([Rectangle::new(band, RGBColor(250, 250, 250).filled())])
            .map_err(e)?;
    }
    for &x in &l.stop_lines {
        ch.draw_series(LineSeries::new([(x, 0.0), (x, width)], HIT.stroke_width(2)))
            .map_err(e)?;
    }
    Ok(())
}

/// Every other party's path, and its box every [`BOX_EVERY_S`] (red: the ego hit it).
fn others<DB: DrawingBackend>(ch: &mut Chart<'_, DB>, r: &ReplayRun) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the traffic: {e}");
    let hit: Vec<&str> = r.run.contacts.iter().map(|c| c.party.as_str()).collect();
    let mut paths: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
    for f in &r.run.frames {
        let all = f.vehicles.iter().chain(&f.pedestrians).chain(&f.obstacles);
        for a in all {
            paths
                .entry(a.party.as_str())
                .or_default()
                .push((a.shape.s, a.shape.d));
            if box_time(f) {
                let c = if hit.contains(&a.party.as_str()) {
                    HIT
                } else {
                    OTHER
                };
                let poly = Polygon::new(corners(&a.shape), c.mix(0.35).filled());
                ch.draw_series([poly]).map_err(e)?;
            }
        }
    }
    for p in paths.values() {
        ch.draw_series(LineSeries::new(p.iter().copied(), OTHER.mix(0.5)))
            .map_err(e)?;
    }
    Ok(())
}

/// The ego's path and boxes, its slow requests and its at-fault collisions.
fn ego<DB: DrawingBackend>(ch: &mut Chart<'_, DB>, r: &ReplayRun, c: RGBColor) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the ego: {e}");
    let frames = &r.run.frames;
    let at = |t: f64| {
        frames
            .iter()
            .min_by(|a, b| (a.t - t).abs().total_cmp(&(b.t - t).abs()))
    };
    let path = frames.iter().map(|f| (f.ego.s, f.ego.d));
    ch.draw_series(LineSeries::new(path, c.stroke_width(3)))
        .map_err(e)?;
    for f in frames.iter().filter(|f| box_time(f)) {
        ch.draw_series([Polygon::new(corners(&f.ego), c.mix(0.45).filled())])
            .map_err(e)?;
    }
    for d in r.run.decisions.iter().filter(|d| d.tier == Tier::Slow) {
        if let Some(f) = at(d.t_s) {
            let tri = TriangleMarker::new((f.ego.s, f.ego.d), 7, BLACK.filled());
            ch.draw_series([tri]).map_err(e)?;
        }
    }
    for k in r.run.contacts.iter().filter(|k| at_fault(k)) {
        if let Some(f) = at(k.t) {
            let x = Cross::new((f.ego.s, f.ego.d), 12, HIT.stroke_width(4));
            ch.draw_series([x]).map_err(e)?;
        }
    }
    Ok(())
}

fn title(scene: &ReplayScene, r: &ReplayRun) -> String {
    let s = &r.scores;
    let faults = if s.at_fault.is_empty() {
        "no at-fault collision".to_string()
    } else {
        s.at_fault.join(", ")
    };
    format!(
        "{} · scene {} ({}) · NC {:.1} DAC {:.0} EP {:.2} PDMS {:.3} · slow calls ▲ {} of {} · {faults}",
        r.key.label(), scene.scene, s.event, s.nc, s.dac, s.ep, s.pdms, s.slow_decisions, s.decisions
    )
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    scene: &ReplayScene,
    i: usize,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing a replay panel: {e}");
    let (Some(r), Some(layout)) = (scene.runs.get(i), scene.layout.as_ref()) else {
        return Ok(());
    };
    let (s, d) = extent(scene, layout);
    let mut ch = ChartBuilder::on(area)
        .caption(title(scene, r), ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(s.0..s.1, d.0..d.1)
        .map_err(e)?;
    ch.configure_mesh()
        .disable_mesh()
        .x_desc("s along the road (m)")
        .y_desc("d (m)")
        .draw()
        .map_err(e)?;
    road(&mut ch, layout, s)?;
    others(&mut ch, r)?;
    ego(&mut ch, r, EGO[i % EGO.len()])
}

/// The replay as an RGB buffer.
pub fn draw(scene: &ReplayScene) -> Result<((u32, u32), Vec<u8>)> {
    let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing the replay: {e}");
        root.fill(&WHITE).map_err(e)?;
        let note = format!(
            "Closed-loop replay of scene {} ({}); boxes every {BOX_EVERY_S} s, grey: other parties, red: what the ego hit, ✕ at-fault collision; lateral scale stretched",
            scene.scene, scene.why
        );
        let (head, body) = root.split_vertically(26);
        head.draw(&Text::new(note, (10, 5), ("sans-serif", 15)))
            .map_err(e)?;
        let panels = body.split_evenly((2, 1));
        for (i, area) in panels.iter().enumerate() {
            panel(area, scene, i)?;
        }
        root.present().map_err(e)?;
    }
    Ok((SIZE, rgb))
}
