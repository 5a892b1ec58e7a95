//! Score vs activation: closed-loop PDMS (with its scene-bootstrap interval) against the
//! share of decisions routed slow, for π_b only (0), the governor at the curve's
//! thresholds and at its calibrated α, π_s only (1), random routing at the governor's rate
//! and the latency-scaled governor.

use anyhow::{anyhow, Result};
use gvla_closedloop::{ClosedLoopReport, StrategyKey, StrategyResult};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

const SIZE: (u32, u32) = (900, 620);
const GOV: RGBColor = RGBColor(230, 120, 20);
const RANDOM: RGBColor = RGBColor(120, 120, 120);
const SCALED: RGBColor = RGBColor(30, 110, 220);

/// One strategy on the curve.
pub struct Point {
    pub label: String,
    pub activation: f64,
    pub pdms: f64,
    pub ci: Option<[f64; 2]>,
    /// On the governor's line (π_b only, thresholds, π_s only) or a marker of its own.
    pub key: StrategyKey,
}

fn point(s: &StrategyResult, label: &str) -> Option<Point> {
    let pdms = s.scores.get(5)?;
    Some(Point {
        label: label.to_string(),
        activation: s.activation?,
        pdms: pdms.mean,
        ci: pdms.ci,
        key: s.key,
    })
}

/// The model strategies and the curve rows of `r`.
pub fn points(r: &ClosedLoopReport) -> Vec<Point> {
    use StrategyKey::*;
    let mut v: Vec<Point> = r
        .strategies
        .iter()
        .filter(|s| {
            matches!(
                s.key,
                BaseOnly | SlowOnly | Governor | Random | GovernorScaled
            )
        })
        .filter_map(|s| point(s, short(s.key)))
        .collect();
    let at = |c: &gvla_closedloop::CurveRow| point(&c.result, &format!("α {:.3}", c.threshold));
    v.extend(r.curve.iter().filter_map(at));
    v
}

/// Labels short enough not to cover each other where points crowd near activation 0.
fn short(k: StrategyKey) -> &'static str {
    match k {
        StrategyKey::BaseOnly => "π_b",
        StrategyKey::SlowOnly => "π_s",
        StrategyKey::Governor => "governor",
        StrategyKey::Random => "random",
        StrategyKey::GovernorScaled => "",
        _ => "",
    }
}

fn on_line(k: StrategyKey) -> bool {
    use StrategyKey::*;
    matches!(k, BaseOnly | SlowOnly | Governor | GovernorAt)
}

fn draw<DB: DrawingBackend>(pts: &[Point], root: &DrawingArea<DB, Shift>) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the curve: {e}");
    root.fill(&WHITE).map_err(e)?;
    let lo = pts
        .iter()
        .map(|p| p.ci.map_or(p.pdms, |c| c[0]))
        .fold(1.0, f64::min);
    let hi = pts
        .iter()
        .map(|p| p.ci.map_or(p.pdms, |c| c[1]))
        .fold(0.0, f64::max);
    let pad = ((hi - lo) * 0.1).max(0.02);
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Closed loop: PDMS vs activation (95 % scene-bootstrap intervals)",
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(-0.03f64..1.03f64, (lo - pad).max(0.0)..(hi + pad).min(1.0))
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("activation (share of decisions routed slow)")
        .y_desc("PDMS")
        .draw()
        .map_err(e)?;
    let mut line: Vec<(f64, f64)> = pts
        .iter()
        .filter(|p| on_line(p.key))
        .map(|p| (p.activation, p.pdms))
        .collect();
    line.sort_by(|a, b| a.0.total_cmp(&b.0));
    chart
        .draw_series(LineSeries::new(line, GOV.stroke_width(2)))
        .map_err(e)?
        .label("π_b only → governor thresholds → π_s only")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GOV.stroke_width(2)));
    for p in pts {
        marker(&mut chart, p)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// One strategy's marker, interval and label.
fn marker<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    p: &Point,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the curve: {e}");
    let c = match p.key {
        StrategyKey::Random => RANDOM,
        StrategyKey::GovernorScaled => SCALED,
        _ => GOV,
    };
    if let Some([a, b]) = p.ci {
        let bar = [(p.activation, a), (p.activation, b)];
        chart
            .draw_series(LineSeries::new(bar, c.mix(0.6)))
            .map_err(e)?;
    }
    let size = if p.key == StrategyKey::GovernorScaled {
        9
    } else {
        5
    };
    let marker = Circle::new((p.activation, p.pdms), size, c.stroke_width(2));
    chart.draw_series(std::iter::once(marker)).map_err(e)?;
    let text = Text::new(p.label.clone(), (p.activation, p.pdms), ("sans-serif", 13));
    chart.draw_series(std::iter::once(text)).map_err(e)?;
    if p.key == StrategyKey::GovernorScaled {
        let c = SCALED;
        chart
            .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
            .map_err(e)?
            .label("governor, α re-picked for this latency")
            .legend(move |(x, y)| Circle::new((x + 10, y), 8, c.stroke_width(2)));
    }
    Ok(())
}

pub fn svg(pts: &[Point]) -> Result<String> {
    let mut s = String::new();
    draw(
        pts,
        &SVGBackend::with_string(&mut s, SIZE).into_drawing_area(),
    )?;
    Ok(s)
}

pub fn bitmap(pts: &[Point]) -> Result<((u32, u32), Vec<u8>)> {
    let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    draw(
        pts,
        &BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area(),
    )?;
    Ok((SIZE, rgb))
}
