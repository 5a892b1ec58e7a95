//! `gvla data import`: logs recorded elsewhere → the decision dataset. The interchange layout
//! (one folder per scene) is documented in `docs/data.md`:
//!
//! ```text
//! FROM/<scene>/poses.csv   t,x,y,heading   (s, m, m, rad; world frame; t increasing)
//! FROM/<scene>/frames.csv  t,path          (PNG/JPEG, path relative to the scene folder)
//! FROM/<scene>/meta.json   {"region": "de", "tags": {...}}   (optional)
//! ```
//!
//! Everything is parsed and checked before anything is written; the first bad row aborts the
//! import with an error naming the file and line, and leaves no output behind. Frame paths
//! are contained in their scene folder (see `import/frames.rs`); every listed frame is
//! checked, used or not. A scene too short for one decision (history + future) is an
//! error, so `meta.json`'s `scenes` always counts scenes that have decisions.

mod frames;

pub use frames::{MAX_FRAME_BYTES, MAX_TABLE_BYTES};

use crate::decision::{decode_image, encode_png};
use crate::{write_dataset, DataError, DatasetMeta, Decision, ImportInfo};
use frames::{csv_err, read_scene_file, Frame};
use gvla_core::{sample_decisions, Horizons, Maneuver, Pose, PoseLog, SceneFacts};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Least gap limit between two pose samples (4 Hz with some jitter), s; see
/// [`ImportConfig::pose_gap_limit`].
const MAX_POSE_GAP_S: f64 = 0.3;
/// The default gap limit's slack over the sampling period t_s (jitter of a log at 1/t_s).
const POSE_GAP_SLACK: f64 = 1.2;
/// Largest distance between a decision time and the frame used for it, s.
const MAX_FRAME_OFFSET_S: f64 = 0.5;

/// Import settings (saved in `meta.json` under `import`). Unknown fields are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImportConfig {
    pub horizons: Horizons,
    pub image_width: u32,
    pub image_height: u32,
    /// Region for scenes whose `meta.json` declares none.
    pub default_region: String,
    /// Largest gap allowed between two pose samples, s; `None`: max(0.3 s, 1.2 · t_s), so a
    /// 2 Hz log (NAVSIM / OpenScene) imports at t_s = 0.5 s.
    pub max_pose_gap_s: Option<f64>,
}

impl ImportConfig {
    /// The gap limit in force (`max_pose_gap_s`, else max(0.3 s, 1.2 · t_s)).
    pub fn pose_gap_limit(&self) -> f64 {
        self.max_pose_gap_s
            .unwrap_or((POSE_GAP_SLACK * self.horizons.dt_s).max(MAX_POSE_GAP_S))
    }
}

impl Default for ImportConfig {
    fn default() -> Self {
        Self {
            horizons: Horizons::default(),
            image_width: 96,
            image_height: 96,
            default_region: "imported".into(),
            max_pose_gap_s: None,
        }
    }
}

#[derive(Debug, Deserialize, Default)]
#[serde(default)]
struct SceneMeta {
    region: Option<String>,
    tags: Option<serde_json::Value>,
}

/// Reads a scene's CSV (contained, capped: `frames::read_scene_file`; RFC 4180 quoting via
/// the `csv` crate; fields trimmed, blank lines skipped) with exactly the given header;
/// returns (line number, fields) per data row.
fn read_csv(path: &Path, header: &[&str]) -> Result<Vec<(usize, Vec<String>)>, DataError> {
    let (dir, name) = (
        path.parent().unwrap_or(Path::new(".")),
        path.file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default(),
    );
    let text = read_scene_file(dir, &name)?
        .ok_or_else(|| DataError::schema(path, format!("{name}: not found in the scene folder")))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let mut records = reader.records();
    let line_of = |r: &csv::StringRecord| r.position().map_or(0, |p| p.line() as usize);
    let bad = |e: csv::Error| {
        let line = e.position().map_or(0, |p| p.line() as usize);
        csv_err(path, line, format!("not readable CSV: {e}"))
    };
    let head = records
        .next()
        .ok_or_else(|| csv_err(path, 1, "empty file"))?
        .map_err(bad)?;
    let got: Vec<String> = head.iter().map(str::to_ascii_lowercase).collect();
    if got != header {
        return Err(csv_err(
            path,
            line_of(&head),
            format!(
                "header must be `{}`, got `{}`",
                header.join(","),
                head.iter().collect::<Vec<_>>().join(",")
            ),
        ));
    }
    records
        .map(|r| {
            let r = r.map_err(bad)?;
            if r.len() != header.len() {
                return Err(csv_err(
                    path,
                    line_of(&r),
                    format!("expected {} fields, got {}", header.len(), r.len()),
                ));
            }
            Ok((line_of(&r), r.iter().map(str::to_string).collect()))
        })
        .collect()
}

fn number(path: &Path, line: usize, column: &str, s: &str) -> Result<f64, DataError> {
    let v: f64 = s.parse().map_err(|_| {
        csv_err(
            path,
            line,
            format!("column `{column}`: `{s}` is not a number"),
        )
    })?;
    if !v.is_finite() {
        return Err(csv_err(
            path,
            line,
            format!("column `{column}`: {s} is not finite"),
        ));
    }
    Ok(v)
}

fn read_poses(path: &Path, max_gap_s: f64) -> Result<PoseLog, DataError> {
    let rows = read_csv(path, &["t", "x", "y", "heading"])?;
    let (mut ts, mut poses) = (
        Vec::with_capacity(rows.len()),
        Vec::with_capacity(rows.len()),
    );
    let mut prev: Option<f64> = None;
    for (line, f) in &rows {
        let t = number(path, *line, "t", &f[0])?;
        if let Some(p) = prev {
            if t <= p {
                return Err(csv_err(
                    path,
                    *line,
                    format!("t = {t} is not after the previous row's {p}"),
                ));
            }
            if t - p > max_gap_s {
                return Err(csv_err(
                    path,
                    *line,
                    format!(
                        "gap of {:.3} s since the previous row exceeds the limit of {max_gap_s} \
                         s (set t_s to the log's period, or the pose-gap limit)",
                        t - p
                    ),
                ));
            }
        }
        prev = Some(t);
        ts.push(t);
        let (x, y) = (
            number(path, *line, "x", &f[1])?,
            number(path, *line, "y", &f[2])?,
        );
        poses.push(Pose::new(x, y, number(path, *line, "heading", &f[3])?));
    }
    PoseLog::new(ts, poses).map_err(|e| csv_err(path, rows.len() + 1, e.to_string()))
}

fn read_frames(path: &Path, scene_dir: &Path) -> Result<Vec<Frame>, DataError> {
    let rows = read_csv(path, &["t", "path"])?;
    frames::frames(path, scene_dir, rows, |line, s| number(path, line, "t", s))
}

fn load_frame(frames_csv: &Path, f: &Frame, cfg: &ImportConfig) -> Result<Vec<u8>, DataError> {
    let bytes = frames::read(frames_csv, f)?;
    let img = decode_image(&bytes)
        .map_err(|e| csv_err(frames_csv, f.line, format!("frame `{}`: {e}", f.rel)))?;
    let img = image::imageops::resize(
        &img,
        cfg.image_width,
        cfg.image_height,
        image::imageops::FilterType::Triangle,
    );
    encode_png(&img)
}

/// Speed at grid index i from the neighbouring grid poses.
fn grid_speed(grid: &[Pose], i: usize, dt: f64) -> f64 {
    let (a, b) = (i.saturating_sub(1), (i + 1).min(grid.len() - 1));
    if a == b {
        return 0.0;
    }
    (grid[b].x - grid[a].x).hypot(grid[b].y - grid[a].y) / ((b - a) as f64 * dt)
}

/// Facts a pose log alone supports: speed, curvature and a kinematic manoeuvre label.
fn log_facts(grid: &[Pose], i: usize, h: &Horizons) -> SceneFacts {
    let v = grid_speed(grid, i, h.dt_s);
    let j = (i + 1).min(grid.len() - 1);
    let dtheta = gvla_core::wrap_angle(grid[j].theta - grid[i].theta);
    let ds = (grid[j].x - grid[i].x).hypot(grid[j].y - grid[i].y);
    let steps3 = ((3.0 / h.dt_s).round() as usize).min(grid.len() - 1 - i);
    let v3 = grid_speed(grid, i + steps3, h.dt_s);
    let stops =
        (i..=(i + h.future_steps).min(grid.len() - 1)).any(|k| grid_speed(grid, k, h.dt_s) < 0.5);
    let maneuver = if stops {
        Maneuver::Stop
    } else if v3 < v - 2.0 {
        Maneuver::SlowDown
    } else {
        Maneuver::KeepLane
    };
    SceneFacts {
        ego_speed_mps: v,
        curvature: if ds > 1e-3 { dtheta / ds } else { 0.0 },
        maneuver,
        ..SceneFacts::default()
    }
}

fn import_scene(
    dir: &Path,
    name: &str,
    cfg: &ImportConfig,
) -> Result<(Option<serde_json::Value>, Vec<Decision>), DataError> {
    let meta_path = dir.join("meta.json");
    let meta: SceneMeta = match read_scene_file(dir, "meta.json")? {
        Some(text) => serde_json::from_str(&text).map_err(|e| DataError::Json {
            path: meta_path.clone(),
            source: e,
        })?,
        None => SceneMeta::default(),
    };
    let region = meta.region.unwrap_or_else(|| cfg.default_region.clone());
    let log = read_poses(&dir.join("poses.csv"), cfg.pose_gap_limit())?;
    let frames_csv = dir.join("frames.csv");
    let frames = read_frames(&frames_csv, dir)?;
    let (t0, grid) = log.resample(cfg.horizons.dt_s)?;
    let windows = sample_decisions(&grid, t0, &cfg.horizons);
    if windows.is_empty() {
        let h = &cfg.horizons;
        let need = (h.past_steps() + h.future_steps) as f64 * h.dt_s;
        return Err(csv_err(
            &dir.join("poses.csv"),
            1,
            format!(
                "scene `{name}` is too short for one decision: {:.2} s of poses, a decision \
                 needs about {need:.2} s (history + future); remove the scene or log more",
                grid.len().saturating_sub(1) as f64 * h.dt_s
            ),
        ));
    }
    let mut out = Vec::new();
    for (k, w) in windows.into_iter().enumerate() {
        let f = frames
            .iter()
            .min_by(|a, b| (a.t - w.t_s).abs().total_cmp(&(b.t - w.t_s).abs()))
            .ok_or_else(|| csv_err(&frames_csv, 2, "no frames"))?;
        if (f.t - w.t_s).abs() > MAX_FRAME_OFFSET_S {
            return Err(csv_err(&frames_csv, f.line, format!("missing frame: none within {MAX_FRAME_OFFSET_S} s of decision time {:.2} s (nearest {:.2} s)", w.t_s, f.t)));
        }
        out.push(Decision {
            id: format!("{name}-{k:02}"),
            scene_id: name.to_string(),
            region: region.clone(),
            t_s: w.t_s,
            facts: log_facts(&grid, w.grid_index, &cfg.horizons),
            history: w.history,
            future: w.future,
            image_png: load_frame(&frames_csv, f, cfg)?,
        });
    }
    Ok((meta.tags, out))
}

/// Imports every scene folder of `from` (sorted by name) into a dataset at `out`.
pub fn import_logs(from: &Path, out: &Path, cfg: &ImportConfig) -> Result<DatasetMeta, DataError> {
    cfg.horizons.validate()?;
    if cfg.image_width == 0
        || cfg.image_height == 0
        || cfg.image_width > 1024
        || cfg.image_height > 1024
    {
        return Err(DataError::Config("image size must be in 1..=1024".into()));
    }
    let gap = cfg.pose_gap_limit();
    if !(gap.is_finite() && gap > 0.0 && gap <= 10.0) {
        return Err(DataError::Config(format!(
            "pose-gap limit {gap} s must be in (0, 10]"
        )));
    }
    let mut scenes: Vec<(String, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(from)
        .map_err(|e| DataError::io(from, e))?
        .flatten()
    {
        let kind = e.file_type().map_err(|err| DataError::io(e.path(), err))?;
        let name = e.file_name().to_string_lossy().into_owned();
        // Not followed, not even stat'ed: it may point outside the input tree.
        if kind.is_symlink() {
            return Err(DataError::schema(
                e.path(),
                format!("`{name}`: symbolic links are not followed (copy the scene folder in)"),
            ));
        }
        if kind.is_dir() {
            scenes.push((name, e.path()));
        }
    }
    scenes.sort();
    if scenes.is_empty() {
        return Err(DataError::schema(
            from,
            "no scene folders (expected <scene>/poses.csv and <scene>/frames.csv)",
        ));
    }
    let mut decisions = Vec::new();
    let mut tags = BTreeMap::new();
    for (name, dir) in &scenes {
        // Each decision carries its scene's region (every scene has one at least, or
        // import_scene fails); DatasetMeta::imported takes the region and counts from them.
        let (t, d) = import_scene(dir, name, cfg)?;
        if let Some(t) = t {
            tags.insert(name.clone(), t);
        }
        decisions.extend(d);
    }
    let import = ImportInfo {
        from: from.display().to_string(),
        default_region: cfg.default_region.clone(),
        scene_tags: tags,
    };
    let size = (cfg.image_width, cfg.image_height);
    let meta = DatasetMeta::imported("import", cfg.horizons.clone(), size, &decisions, import);
    write_dataset(out, &meta, &decisions)?;
    Ok(meta)
}
