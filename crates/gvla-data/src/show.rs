//! `gvla data show`: a decision card — the image enlarged with history (blue) and future
//! (green) drawn in, the same trajectories in metres, and the privileged facts beside.

use crate::{DataError, DatasetMeta, Decision, RasterConfig};
use gvla_core::{SceneFacts, Waypoint};
use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::Path;

const SCALE: u32 = 4;
const PLOT_W: u32 = 300;
const TEXT_W: u32 = 430;
const FONT: &str = "sans-serif";

fn font_ready() {
    // Registering twice is harmless; a failure only means text falls back to nothing.
    let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
}

fn draw_err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> DataError + '_ {
    move |e| DataError::Image {
        path: path.into(),
        message: e.to_string(),
    }
}

/// Writes a card per decision, stacked vertically, as a PNG at `out` (atomically).
pub fn show_decisions(
    meta: &DatasetMeta,
    decisions: &[&Decision],
    out: &Path,
) -> Result<(), DataError> {
    font_ready();
    if decisions.is_empty() {
        return Err(DataError::Config("no decisions to show".into()));
    }
    let (iw, ih) = (meta.image_width * SCALE, meta.image_height * SCALE);
    let card_h = ih.max(400) + 10;
    let (w, h) = (iw + PLOT_W + TEXT_W + 30, card_h * decisions.len() as u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let raster = meta.generator.as_ref().map(|g| g.raster.clone());
    for (k, d) in decisions.iter().enumerate() {
        blit(&mut buf, w, d, (5, k as u32 * card_h + 5), SCALE)?;
    }
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        for (k, d) in decisions.iter().enumerate() {
            let y0 = (k as u32 * card_h) as i32;
            if let Some(r) = &raster {
                // A sub-area clips the waypoints that lie outside the image.
                let img_area = root.clone().shrink((5, y0 + 5), (iw, ih));
                overlay(&img_area, d, r, (0, 0), (iw, ih)).map_err(draw_err(out))?;
            }
            let plot = root
                .clone()
                .shrink(((iw + 15) as i32, y0 + 5), (PLOT_W, ih.max(400)));
            trajectory_plot(&plot, d, raster.as_ref()).map_err(draw_err(out))?;
            let text = root
                .clone()
                .shrink(((iw + PLOT_W + 25) as i32, y0 + 5), (TEXT_W, ih.max(400)));
            for (i, line) in fact_lines(d).iter().enumerate() {
                text.draw(&Text::new(
                    line.clone(),
                    (0, 17 * i as i32),
                    (FONT, 15).into_font().color(&BLACK),
                ))
                .map_err(draw_err(out))?;
            }
        }
        root.present().map_err(draw_err(out))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).ok_or_else(|| DataError::Image {
        path: out.into(),
        message: "buffer size".into(),
    })?;
    let png = crate::encode_png(&img)?;
    crate::write_atomic(out, &png)
}

fn blit(buf: &mut [u8], w: u32, d: &Decision, at: (u32, u32), scale: u32) -> Result<(), DataError> {
    let img = d.image()?;
    for y in 0..img.height() * scale {
        for x in 0..img.width() * scale {
            let p = img.get_pixel(x / scale, y / scale);
            let i = (((at.1 + y) * w + at.0 + x) * 3) as usize;
            if i + 2 < buf.len() {
                buf[i..i + 3].copy_from_slice(&p.0);
            }
        }
    }
    Ok(())
}

fn to_px(r: &RasterConfig, wp: &Waypoint, at: (i32, i32), size: (u32, u32)) -> (i32, i32) {
    let col = (r.half_width_m - wp.dy) / (2.0 * r.half_width_m) * size.0 as f64;
    let row = (r.ahead_m - wp.dx) / (r.ahead_m + r.behind_m) * size.1 as f64;
    (at.0 + col as i32, at.1 + row as i32)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn overlay(
    root: &Area<'_>,
    d: &Decision,
    r: &RasterConfig,
    at: (i32, i32),
    size: (u32, u32),
) -> Result<(), Box<dyn std::error::Error>> {
    let blue = RGBColor(0, 200, 255);
    let green = RGBColor(60, 255, 60);
    for wp in &d.history {
        root.draw(&Circle::new(to_px(r, wp, at, size), 3, blue.filled()))?;
    }
    for wp in &d.future {
        root.draw(&Circle::new(to_px(r, wp, at, size), 3, green.filled()))?;
    }
    Ok(())
}

fn trajectory_plot(
    area: &Area<'_>,
    d: &Decision,
    r: Option<&RasterConfig>,
) -> Result<(), Box<dyn std::error::Error>> {
    let ahead = d
        .future
        .iter()
        .map(|w| w.dx)
        .fold(r.map_or(20.0, |r| r.ahead_m), f64::max);
    let behind = d
        .history
        .iter()
        .map(|w| -w.dx)
        .fold(r.map_or(5.0, |r| r.behind_m), f64::max);
    let half = d
        .future
        .iter()
        .chain(&d.history)
        .map(|w| w.dy.abs())
        .fold(r.map_or(6.0, |r| r.half_width_m), f64::max);
    let mut chart = ChartBuilder::on(area)
        .caption("trajectory, body frame (m)", (FONT, 14))
        .margin(6)
        .x_label_area_size(22)
        .y_label_area_size(30)
        .build_cartesian_2d(half..-half, -behind..ahead)?;
    chart
        .configure_mesh()
        .x_desc("y (left)")
        .y_desc("x (ahead)")
        .label_style((FONT, 11))
        .draw()?;
    chart.draw_series(LineSeries::new(
        d.history.iter().map(|w| (w.dy, w.dx)),
        BLUE.stroke_width(2),
    ))?;
    chart.draw_series(
        d.history
            .iter()
            .map(|w| Circle::new((w.dy, w.dx), 3, BLUE.filled())),
    )?;
    chart.draw_series(LineSeries::new(
        std::iter::once((0.0, 0.0)).chain(d.future.iter().map(|w| (w.dy, w.dx))),
        GREEN.stroke_width(2),
    ))?;
    chart.draw_series(
        d.future
            .iter()
            .map(|w| Circle::new((w.dy, w.dx), 3, GREEN.filled())),
    )?;
    Ok(())
}

/// The facts as short lines of text.
pub fn fact_lines(d: &Decision) -> Vec<String> {
    let f: &SceneFacts = &d.facts;
    let mut out = vec![
        format!("{}  ({} t = {:.2} s)", d.id, d.region, d.t_s),
        format!(
            "event: {}   manoeuvre: {}",
            f.event.as_str(),
            f.maneuver.as_str()
        ),
        format!(
            "speed {:.1} m/s (limit {:.1}), {}",
            f.ego_speed_mps,
            f.speed_limit_mps,
            if f.urban { "urban" } else { "highway" }
        ),
        format!(
            "lane {} of {} (0 = right), curvature {:+.4} 1/m",
            f.lane_index, f.lane_count, f.curvature
        ),
    ];
    out.push(match &f.lead {
        Some(l) => format!(
            "lead: gap {:.1} m, {:.1} m/s{}{}",
            l.gap_m,
            l.speed_mps,
            if l.braking { ", braking" } else { "" },
            if l.emergency { " (EMERGENCY)" } else { "" }
        ),
        None => "lead: none".into(),
    });
    if let Some(l) = &f.light {
        out.push(format!("light: {:?} in {:.1} m", l.state, l.distance_m));
    }
    for o in &f.obstacles {
        out.push(format!(
            "obstacle: {} {:.1} m ahead, lane offset {:+}",
            o.kind, o.ahead_m, o.lane_offset
        ));
    }
    for p in f.pedestrians.iter().take(3) {
        out.push(format!(
            "pedestrian: {:.1} m ahead, {:+.1} m lateral{}",
            p.ahead_m,
            p.lateral_m,
            if p.crossing { ", crossing" } else { "" }
        ));
    }
    for n in f.neighbours.iter().take(4) {
        out.push(format!(
            "neighbour: lane {:+}, {:+.1} m, {:.1} m/s{}{}",
            n.lane_offset,
            n.ahead_m,
            n.speed_mps,
            if n.braking { ", braking" } else { "" },
            if n.cutting_in { ", CUTTING IN" } else { "" }
        ));
    }
    if let Some(last) = d.future.last() {
        out.push(format!(
            "future @6 s: {:.1} m ahead, {:+.1} m left, {:+.1} deg",
            last.dx,
            last.dy,
            last.dtheta.to_degrees()
        ));
    }
    out
}
