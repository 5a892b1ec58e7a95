//! The pictures of a report (SVG, plotters): ROC curves of the score-based routers, the
//! Fig. 2 scatter (governor probability vs base ADE with the ε_90 and α lines), ADE CDFs.

use std::error::Error;
use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::report::{atomic_write, EvalReport};
use crate::EvalError;

type PlotResult = Result<(), Box<dyn Error>>;
const SIZE: (u32, u32) = (900, 650);
const COLORS: [RGBColor; 7] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
];

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Text metrics need a registered font; a failure only degrades labels.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn roc<DB: DrawingBackend>(report: &EvalReport, root: &DrawingArea<DB, Shift>) -> PlotResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(root)
        .caption(
            "ROC on the test region (labels: base ADE ≥ ε_90)",
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..1f64, 0f64..1f64)?;
    chart
        .configure_mesh()
        .x_desc("false-positive rate")
        .y_desc("true-positive rate")
        .draw()?;
    chart.draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], BLACK.mix(0.3)))?;
    for (i, m) in report.strategies.iter().enumerate() {
        let Some(r) = &m.router else { continue };
        let c = COLORS[i % COLORS.len()];
        let pts: Vec<(f64, f64)> = r
            .roc
            .fpr
            .iter()
            .copied()
            .zip(r.roc.tpr.iter().copied())
            .collect();
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
            .label(format!("{} (AUROC {:.3})", m.name, r.test_auroc))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart.draw_series(std::iter::once(Circle::new(
            (r.test_fpr, r.test_tpr),
            6,
            c.filled(),
        )))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn upper(xs: impl Iterator<Item = f64>, q: f64) -> f64 {
    let v: Vec<f64> = xs.filter(|x| x.is_finite()).collect();
    gvla_core::percentile(&v, q).unwrap_or(1.0).max(1e-9)
}

fn scatter<DB: DrawingBackend>(report: &EvalReport, root: &DrawingArea<DB, Shift>) -> PlotResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let xmax = upper(report.scatter.iter().map(|p| p.base_ade), 99.5).max(report.epsilon_90 * 1.2);
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Governor probability vs base ADE on the test region (Fig. 2)",
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..xmax, 0f64..1f64)?;
    chart
        .configure_mesh()
        .x_desc("base ADE (m)")
        .y_desc("r_φ (governor probability)")
        .draw()?;
    for (tail, c) in [(false, COLORS[0]), (true, COLORS[3])] {
        let pts = report
            .scatter
            .iter()
            .filter(|p| p.long_tail == tail && p.base_ade <= xmax);
        chart
            .draw_series(
                pts.map(|p| Circle::new((p.base_ade, p.probability), 2, c.mix(0.5).filled())),
            )?
            .label(if tail {
                "long tail (ADE ≥ ε_90)"
            } else {
                "nominal"
            })
            .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
    }
    let (eps, alpha) = (report.epsilon_90, report.governor_threshold);
    chart
        .draw_series(LineSeries::new(
            [(eps, 0.0), (eps, 1.0)],
            BLACK.stroke_width(2),
        ))?
        .label(format!("ε_90 = {eps:.3} m"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            [(0.0, alpha), (xmax, alpha)],
            COLORS[2].stroke_width(2),
        ))?
        .label(format!("α = {alpha:.4}"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], COLORS[2].stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn cdf<DB: DrawingBackend>(report: &EvalReport, root: &DrawingArea<DB, Shift>) -> PlotResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let xmax = upper(
        report
            .strategies
            .iter()
            .flat_map(|m| m.per_decision_ade.iter().copied()),
        99.0,
    );
    let mut chart = ChartBuilder::on(root)
        .caption(
            "ADE distribution per routing strategy (test region)",
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..xmax, 0f64..1f64)?;
    chart
        .configure_mesh()
        .x_desc("ADE (m)")
        .y_desc("fraction of decisions ≤ ADE")
        .draw()?;
    for (i, m) in report.strategies.iter().enumerate() {
        let mut v = m.per_decision_ade.clone();
        v.sort_by(f64::total_cmp);
        let n = v.len().max(1);
        let step = (n / 1500).max(1);
        let pts: Vec<(f64, f64)> = v
            .iter()
            .enumerate()
            .step_by(step)
            .map(|(j, &a)| (a.min(xmax), (j + 1) as f64 / n as f64))
            .collect();
        let c = COLORS[i % COLORS.len()];
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
            .label(m.name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// PNG bytes of an RGB buffer of `size` pixels.
fn encode_png(size: (u32, u32), rgb: Vec<u8>) -> Result<Vec<u8>, Box<dyn Error>> {
    let img = image::RgbImage::from_raw(size.0, size.1, rgb).ok_or("bitmap buffer size")?;
    Ok(gvla_data::encode_png(&img)?)
}

macro_rules! both {
    ($draw:ident, $report:expr, $dir:expr, $name:expr) => {{
        let svg_path = $dir.join(format!("{}.svg", $name));
        let plot_err = |path: &Path, e: Box<dyn Error>| EvalError::Plot {
            path: path.to_path_buf(),
            problem: e.to_string(),
        };
        let mut s = String::new();
        $draw(
            $report,
            &SVGBackend::with_string(&mut s, SIZE).into_drawing_area(),
        )
        .map_err(|e| plot_err(&svg_path, e))?;
        atomic_write(&svg_path, s.as_bytes())?;
        // The bitmap backend draws into an RGB buffer; the workspace `image` crate encodes it.
        let png_path = $dir.join(format!("{}.png", $name));
        let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
        $draw(
            $report,
            &BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area(),
        )
        .map_err(|e| plot_err(&png_path, e))?;
        let png = encode_png(SIZE, rgb).map_err(|e| plot_err(&png_path, e))?;
        atomic_write(&png_path, &png)?;
    }};
}

/// Draws the three pictures into `dir`, each as SVG and PNG.
pub(crate) fn write_all(report: &EvalReport, dir: &Path) -> Result<(), EvalError> {
    fonts();
    both!(roc, report, dir, "roc");
    both!(scatter, report, dir, "fig2_scatter");
    both!(cdf, report, dir, "ade_cdf");
    Ok(())
}
