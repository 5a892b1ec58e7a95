//! Many scenes: in parallel (rayon) but byte-identical for a seed, since every scene has its
//! own seed and results are collected in index order.

use super::scene::{simulate_scene, SceneOutput};
use crate::{write_dataset, DataError, DatasetMeta, Region, SimConfig, SCHEMA_VERSION};
use gvla_core::{EventKind, Progress};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;
use std::time::Instant;

/// Simulates scenes `0..scenes` of `region`, reporting each finished scene to `progress`
/// (a task named after the region).
pub fn simulate_scenes(
    cfg: &SimConfig,
    region: Region,
    scenes: usize,
    seed: u64,
    progress: &dyn Progress,
) -> Result<Vec<SceneOutput>, DataError> {
    simulate_scene_range(cfg, region, 0..scenes, seed, progress)
}

/// Simulates scenes `range` of the seed's stream (scene `i` is the same scene in any range
/// that holds it), so more scenes of one distribution can be drawn later without repeating
/// a scene or an id.
pub fn simulate_scene_range(
    cfg: &SimConfig,
    region: Region,
    range: Range<usize>,
    seed: u64,
    progress: &dyn Progress,
) -> Result<Vec<SceneOutput>, DataError> {
    cfg.validate()?;
    let task = progress.task(region.as_str(), range.len() as u64);
    let out: Result<Vec<SceneOutput>, DataError> = range
        .into_par_iter()
        .map(|i| {
            let r = simulate_scene(cfg, region, i, seed);
            task.advance(1);
            r
        })
        .collect();
    out
}

/// Generates a decision dataset of `scenes` scenes into `out` (written atomically).
pub fn simulate_to_dir(
    cfg: &SimConfig,
    region: Region,
    scenes: usize,
    seed: u64,
    out: &Path,
    progress: &dyn Progress,
) -> Result<DatasetMeta, DataError> {
    simulate_range_to_dir(cfg, region, 0..scenes, seed, out, progress)
}

/// Generates the decision dataset of scenes `range` of the seed's stream into `out`.
pub fn simulate_range_to_dir(
    cfg: &SimConfig,
    region: Region,
    range: Range<usize>,
    seed: u64,
    out: &Path,
    progress: &dyn Progress,
) -> Result<DatasetMeta, DataError> {
    let (first_scene, scenes) = (range.start, range.len());
    let results = simulate_scene_range(cfg, region, range, seed, progress)?;
    let collisions: usize = results.iter().map(|r| r.collisions.len()).sum();
    if collisions > 0 {
        tracing::warn!(
            collisions,
            "the expert collided in the generated scenes (see `gvla sim --audit`)"
        );
    }
    let decisions: Vec<_> = results.into_iter().flat_map(|r| r.decisions).collect();
    let meta = DatasetMeta {
        schema_version: SCHEMA_VERSION,
        source: "sim".into(),
        region: region.as_str().into(),
        horizons: cfg.horizons.clone(),
        image_width: cfg.raster.width,
        image_height: cfg.raster.height,
        seed: Some(seed),
        scenes,
        first_scene,
        decisions: decisions.len(),
        generator: Some(cfg.clone()),
        import: None,
    };
    write_dataset(out, &meta, &decisions)?;
    Ok(meta)
}

/// What `gvla sim --audit` measures: expert collisions and throughput.
#[derive(Debug, Clone, Serialize)]
pub struct AuditReport {
    pub region: String,
    pub scenes: usize,
    pub decisions: usize,
    pub collisions: usize,
    /// Scene index and what the expert hit, for every scene with a collision.
    pub collision_scenes: Vec<(usize, Vec<String>)>,
    /// Scenes per drawn event kind, and how many of them fired.
    pub events_drawn: BTreeMap<String, usize>,
    pub events_fired: BTreeMap<String, usize>,
    pub simulated_s: f64,
    pub wall_s: f64,
    pub simulated_s_per_wall_s: f64,
    pub threads: usize,
}

/// Simulates `scenes` scenes (images included) and counts expert collisions.
pub fn audit(
    cfg: &SimConfig,
    region: Region,
    scenes: usize,
    seed: u64,
    progress: &dyn Progress,
) -> Result<AuditReport, DataError> {
    let start = Instant::now();
    let results = simulate_scenes(cfg, region, scenes, seed, progress)?;
    let wall_s = start.elapsed().as_secs_f64();
    let simulated_s: f64 = results.iter().map(|r| r.simulated_s).sum();
    let mut drawn = BTreeMap::new();
    let mut fired = BTreeMap::new();
    for r in &results {
        if r.event != EventKind::None {
            *drawn.entry(r.event.as_str().to_string()).or_insert(0) += 1;
            if r.event_fired {
                *fired.entry(r.event.as_str().to_string()).or_insert(0) += 1;
            }
        }
    }
    let collision_scenes: Vec<(usize, Vec<String>)> = results
        .iter()
        .enumerate()
        .filter(|(_, r)| !r.collisions.is_empty())
        .map(|(i, r)| (i, r.collisions.clone()))
        .collect();
    Ok(AuditReport {
        region: region.as_str().into(),
        scenes,
        decisions: results.iter().map(|r| r.decisions.len()).sum(),
        collisions: collision_scenes.iter().map(|c| c.1.len()).sum(),
        collision_scenes,
        events_drawn: drawn,
        events_fired: fired,
        simulated_s,
        wall_s,
        simulated_s_per_wall_s: simulated_s / wall_s.max(1e-9),
        threads: rayon::current_num_threads(),
    })
}

/// [`audit`] on a dedicated pool of `threads` worker threads (1 = the sequential baseline).
pub fn audit_on_threads(
    cfg: &SimConfig,
    region: Region,
    scenes: usize,
    seed: u64,
    threads: usize,
    progress: &dyn Progress,
) -> Result<AuditReport, DataError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| DataError::Config(format!("thread pool: {e}")))?;
    pool.install(|| audit(cfg, region, scenes, seed, progress))
}
