//! The pictures of a closed-loop run, written beside its report: the top-down replay of
//! one scene under π_b only and the governor (`closed_loop_replay.png`) and the
//! score-vs-activation curve (`closed_loop_curve.svg` / `.png`). Drawn with plotters into
//! memory, then written atomically.

mod curve;
mod replay;

use anyhow::{anyhow, Result};
use gvla_closedloop::ClosedLoopReport;
use plotters::style::FontStyle;
use std::path::{Path, PathBuf};

pub const REPLAY_PNG: &str = "closed_loop_replay.png";
pub const CURVE_SVG: &str = "closed_loop_curve.svg";
pub const CURVE_PNG: &str = "closed_loop_curve.png";

fn fonts() {
    // Text metrics need a registered font; a failure only degrades labels.
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
}

/// PNG bytes of an RGB buffer of `size` pixels.
fn png(size: (u32, u32), rgb: Vec<u8>, what: &Path) -> Result<Vec<u8>> {
    let img = image::RgbImage::from_raw(size.0, size.1, rgb)
        .ok_or_else(|| anyhow!("bitmap buffer size for {}", what.display()))?;
    Ok(gvla_data::encode_png(&img)?)
}

/// Writes every picture the report has the data for into `dir`; returns their paths.
pub fn write_pictures(r: &ClosedLoopReport, dir: &Path) -> Result<Vec<PathBuf>> {
    fonts();
    let mut written = Vec::new();
    if let Some(p) = &r.picture {
        let path = dir.join(REPLAY_PNG);
        let (size, rgb) = replay::draw(p)?;
        gvla_data::write_atomic(&path, &png(size, rgb, &path)?)?;
        written.push(path);
    }
    let points = curve::points(r);
    if points.len() >= 2 {
        let svg = dir.join(CURVE_SVG);
        gvla_data::write_atomic(&svg, curve::svg(&points)?.as_bytes())?;
        let path = dir.join(CURVE_PNG);
        let (size, rgb) = curve::bitmap(&points)?;
        gvla_data::write_atomic(&path, &png(size, rgb, &path)?)?;
        written.extend([svg, path]);
    }
    Ok(written)
}
