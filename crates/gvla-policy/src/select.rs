//! Policy specs for the command line, and the scene-level train/validation split.

use crate::api::{Policy, PolicyError};
use crate::baselines::{ConstantVelocity, MeanTrajectory};
use crate::vla::MicroVla;
use gvla_core::Horizons;
use gvla_data::Decision;
use std::path::Path;

/// Opens a policy by spec: `constant-velocity` (or `cv`), a mean-trajectory `.json`
/// file, or a micro VLA checkpoint directory.
pub fn load_policy(spec: &str) -> Result<Box<dyn Policy>, PolicyError> {
    match spec {
        "constant-velocity" | "cv" => Ok(Box::new(ConstantVelocity::new(Horizons::default()))),
        _ => {
            let p = Path::new(spec);
            if p.is_dir() {
                Ok(Box::new(MicroVla::load(p)?))
            } else if p.extension().is_some_and(|e| e == "json") && p.is_file() {
                Ok(Box::new(MeanTrajectory::load(p)?))
            } else {
                Err(PolicyError::Input(format!(
                    "policy {spec:?}: expected `constant-velocity`, a mean-trajectory .json file or a checkpoint directory"
                )))
            }
        }
    }
}

/// FNV-1a: stable across Rust versions (unlike `DefaultHasher`), so splits are reproducible.
fn fnv1a(seed: u64, s: &str) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Whether a scene belongs to the validation split (`val_frac` of scenes, by a seeded hash).
pub fn is_val_scene(scene_id: &str, val_frac: f64, seed: u64) -> bool {
    ((fnv1a(seed, scene_id) % 10_000) as f64) < val_frac * 10_000.0
}

/// The fold (0..`folds`) of a scene, by the same seeded hash as [`is_val_scene`].
pub fn scene_fold(scene_id: &str, folds: usize, seed: u64) -> usize {
    (fnv1a(seed, scene_id) % folds.max(1) as u64) as usize
}

/// Splits decisions by scene (no scene contributes to both sides).
pub fn split_by_scene(
    decisions: Vec<Decision>,
    val_frac: f64,
    seed: u64,
) -> (Vec<Decision>, Vec<Decision>) {
    decisions
        .into_iter()
        .partition(|d| !is_val_scene(&d.scene_id, val_frac, seed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_keeps_scenes_whole_and_is_stable() {
        let d = crate::testutil::synthetic(200, 1, 8);
        let (tr, va) = split_by_scene(d.clone(), 0.3, 7);
        assert_eq!(tr.len() + va.len(), 200);
        assert!(!va.is_empty() && !tr.is_empty());
        for v in &va {
            assert!(tr.iter().all(|t| t.scene_id != v.scene_id));
        }
        let (tr2, _) = split_by_scene(d, 0.3, 7);
        assert_eq!(tr.len(), tr2.len());
        assert!(load_policy("cv").is_ok());
        assert!(load_policy("/nonexistent").is_err());
    }
}
