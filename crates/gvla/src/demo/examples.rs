//! Example decisions for the report: the front-view image enlarged, the ground truth, the
//! fast and the slow plans drawn in, the governor's score and the chain of thought beside it.

use super::pipeline::Layout;
use anyhow::{anyhow, Result};
use gvla_core::{LongTail, Waypoint};
use gvla_data::{
    decode_image, load_decisions, read_scored, Dataset, Decision, RasterConfig, ScoredDecision,
};
use gvla_governor::Governor;
use gvla_policy::LatentVla;
use plotters::prelude::*;
use plotters::style::FontStyle;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

const SCALE: u32 = 4;

/// Which decisions an example kind selects: (governor score, scored row) → bool.
type Pick = Box<dyn Fn(f64, &ScoredDecision) -> bool>;
const PANEL: (u32, u32) = (1000, 420);

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Example {
    pub decision_id: String,
    pub kind: String,
    pub event: String,
    pub governor_score: f64,
    pub routed: bool,
    pub base_ade: f64,
    pub slow_ade: Option<f64>,
    pub reasoning: Option<String>,
    /// The latent student's ADE and its verbalised reasoning for the same decision (absent
    /// where the demo has no latent tier).
    #[serde(default)]
    pub latent_ade: Option<f64>,
    #[serde(default)]
    pub latent_reasoning: Option<String>,
    /// Relative to the report directory.
    pub image: String,
}

/// The verbalised reasoning of `d` by the latent student (off the action path); a text
/// that did not end within the verbalizer's cap is shown as far as it got.
fn explain(student: &LatentVla, d: &Decision, h: &gvla_core::Horizons) -> Result<String> {
    match student.explain(&d.context(h)?) {
        Ok(t) => Ok(t),
        Err(gvla_policy::PolicyError::Unparseable { text, .. }) => Ok(format!("{text} …")),
        Err(e) => Err(e.into()),
    }
}

/// Picks hits, mundane decisions, false alarms and misses of the governor on `de`, in that
/// order of preference, and draws each one.
/// `table`: the scored `de` table to pick from (the latent-merged one where `student` is
/// given, so each example carries the student's ADE too).
pub fn draw(
    l: &Layout,
    g: &Governor,
    (table, student): (&str, Option<&LatentVla>),
    n: usize,
) -> Result<Vec<Example>> {
    let rows = read_scored(&l.scored(table))?;
    let Dataset {
        meta,
        decisions: ds,
    } = load_decisions(&l.data("de"))?;
    let by_id: HashMap<&str, &Decision> = ds.iter().map(|d| (d.id.as_str(), d)).collect();
    let raster = meta.generator.map(|g| g.raster).unwrap_or_default();
    let alpha = f64::from(g.threshold());
    let tail = LongTail::new(g.epsilon_90());
    let mut scored: Vec<(f64, &ScoredDecision)> = Vec::new();
    for r in &rows {
        scored.push((f64::from(g.score(&r.embedding)?), r));
    }
    // Highest score first, ties broken by id so the choice is deterministic.
    scored.sort_by(|a, b| {
        b.0.total_cmp(&a.0)
            .then(a.1.decision_id.cmp(&b.1.decision_id))
    });
    let kinds = kinds(alpha, tail);
    let dir = l.root.join("examples");
    std::fs::create_dir_all(&dir)?;
    let mut out = Vec::new();
    for (kind, pred) in kinds.iter().cycle().take(n.max(1) * 4) {
        if out.len() >= n {
            break;
        }
        let pick = scored.iter().find(|(s, r)| {
            pred(*s, r) && !out.iter().any(|e: &Example| e.decision_id == r.decision_id)
        });
        let Some((s, r)) = pick else { continue };
        let d = by_id.get(r.decision_id.as_str()).ok_or_else(|| {
            anyhow!(
                "decision {} is scored but not in the de dataset",
                r.decision_id
            )
        })?;
        let file = format!("{}.png", r.decision_id);
        panel(d, r, *s, alpha, kind, &raster, &dir.join(&file))?;
        let latent_reasoning = match student {
            Some(z) => Some(explain(z, d, &meta.horizons)?),
            None => None,
        };
        out.push(Example {
            decision_id: r.decision_id.clone(),
            kind: (*kind).to_string(),
            event: d.facts.event.as_str().to_string(),
            governor_score: *s,
            routed: *s > alpha,
            base_ade: r.base_ade,
            slow_ade: r.slow_ade,
            reasoning: r.reasoning.clone(),
            latent_ade: r.latent_ade,
            latent_reasoning,
            image: format!("examples/{file}"),
        });
    }
    Ok(out)
}

/// The example kinds in order of preference, each with the decisions it selects.
fn kinds(alpha: f64, tail: LongTail) -> [(&'static str, Pick); 4] {
    [
        (
            "caught long tail",
            Box::new(move |s, r| s > alpha && tail.contains(r.base_ade)),
        ),
        (
            "mundane, kept fast",
            Box::new(move |s, r| s <= alpha && !tail.contains(r.base_ade)),
        ),
        (
            "false alarm",
            Box::new(move |s, r| s > alpha && !tail.contains(r.base_ade)),
        ),
        (
            "missed long tail",
            Box::new(move |s, r| s <= alpha && tail.contains(r.base_ade)),
        ),
    ]
}

/// Body-frame metres → pixels of the enlarged raster (ego reference at `behind_m` from the
/// bottom, heading up, left is −x in the image).
fn to_px(w: &Waypoint, r: &RasterConfig) -> (i32, i32) {
    let (wd, ht) = (f64::from(r.width * SCALE), f64::from(r.height * SCALE));
    let px = wd / 2.0 - w.dy / r.half_width_m * wd / 2.0;
    let py = ht * (r.ahead_m - w.dx) / (r.ahead_m + r.behind_m);
    (px.round() as i32, py.round() as i32)
}

fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = vec![String::new()];
    for word in text.split_whitespace() {
        let cur = lines.last_mut().map(|l| l.len()).unwrap_or(0);
        if cur + word.len() + 1 > width {
            lines.push(String::new());
        }
        if let Some(l) = lines.last_mut() {
            if !l.is_empty() {
                l.push(' ');
            }
            l.push_str(word);
        }
    }
    lines
}

#[allow(clippy::too_many_arguments)]
fn panel(
    d: &Decision,
    r: &ScoredDecision,
    score: f64,
    alpha: f64,
    kind: &str,
    raster: &RasterConfig,
    path: &std::path::Path,
) -> Result<()> {
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let img = decode_image(&d.image_png)?;
    // The bitmap backend draws into an RGB buffer; the workspace `image` crate encodes it.
    let mut rgb = vec![0u8; (PANEL.0 * PANEL.1 * 3) as usize];
    let root = BitMapBackend::with_buffer(&mut rgb, PANEL).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e:?}", path.display());
    root.fill(&WHITE).map_err(e)?;
    for (x, y, p) in img.enumerate_pixels() {
        let c = RGBColor(p[0], p[1], p[2]);
        let (x0, y0) = ((x * SCALE) as i32, (y * SCALE) as i32);
        let s = SCALE as i32;
        root.draw(&Rectangle::new([(x0, y0), (x0 + s, y0 + s)], c.filled()))
            .map_err(e)?;
    }
    let mut history: Vec<Waypoint> = d.history.clone();
    history.reverse();
    let lines: [(&[Waypoint], RGBColor, &str); 4] = [
        (&history, RGBColor(120, 120, 120), "history"),
        (&d.future, RGBColor(0, 200, 0), "ground truth"),
        (
            r.base_waypoints.as_deref().unwrap_or(&[]),
            RGBColor(30, 110, 255),
            "fast plan",
        ),
        (
            r.slow_waypoints.as_deref().unwrap_or(&[]),
            RGBColor(255, 140, 0),
            "slow plan",
        ),
    ];
    for (pts, c, _) in &lines {
        let px: Vec<(i32, i32)> = std::iter::once(Waypoint::ZERO)
            .chain(pts.iter().copied())
            .map(|w| to_px(&w, raster))
            .collect();
        root.draw(&PathElement::new(px, c.stroke_width(3)))
            .map_err(e)?;
    }
    let legend: Vec<(RGBColor, &str)> = lines.iter().map(|(_, c, n)| (*c, *n)).collect();
    let x0 = (raster.width * SCALE + 20) as i32;
    caption(&root, x0, d, r, score, alpha, kind, &legend, path)?;
    root.present().map_err(e)?;
    drop(root); // releases the buffer
    let img = image::RgbImage::from_raw(PANEL.0, PANEL.1, rgb)
        .ok_or_else(|| anyhow!("panel buffer size for {}", path.display()))?;
    gvla_data::write_atomic(path, &gvla_data::encode_png(&img)?)?;
    Ok(())
}

/// The text column of a panel: decision, event, route, errors, legend, chain of thought.
#[allow(clippy::too_many_arguments)]
fn caption<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    x0: i32,
    d: &Decision,
    r: &ScoredDecision,
    score: f64,
    alpha: f64,
    kind: &str,
    legend: &[(RGBColor, &str)],
    path: &std::path::Path,
) -> Result<()> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing {}: {e:?}", path.display());
    let mut y = 10;
    let mut text = |s: &str, size: u32, c: &RGBColor| -> Result<()> {
        root.draw(&Text::new(
            s.to_string(),
            (x0, y),
            ("sans-serif", size).into_font().color(c),
        ))
        .map_err(e)?;
        y += size as i32 + 6;
        Ok(())
    };
    text(&format!("{} — {kind}", d.id), 20, &BLACK)?;
    text(
        &format!(
            "event: {}   expert: {}",
            d.facts.event.as_str(),
            d.facts.maneuver.as_str()
        ),
        15,
        &BLACK,
    )?;
    let route = if score > alpha {
        "slow (routed)"
    } else {
        "fast"
    };
    text(
        &format!("governor r = {score:.3}   α = {alpha:.3}   → {route}"),
        15,
        &BLACK,
    )?;
    let slow = r
        .slow_ade
        .map(|a| format!("{a:.2} m"))
        .unwrap_or_else(|| "—".into());
    text(
        &format!("ADE fast {:.2} m   slow {slow}", r.base_ade),
        15,
        &BLACK,
    )?;
    for (c, name) in legend {
        text(&format!("━━ {name}"), 14, c)?;
    }
    text("chain of thought (slow policy):", 15, &BLACK)?;
    for l in wrap(r.reasoning.as_deref().unwrap_or("(none)"), 70) {
        text(&l, 13, &RGBColor(60, 60, 60))?;
    }
    Ok(())
}
