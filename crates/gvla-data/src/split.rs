//! Scene-level splits and folds: the one rule every crate uses (policy training, scoring,
//! the governor's cross-fitting and the demo's `de` calibration split), so no scene ever
//! lands on both sides of a split. A scene's side is a seeded FNV-1a 64 hash of its id,
//! stable across Rust versions and platforms.

use crate::Decision;
use gvla_core::fnv1a64;

/// Resolution of the validation share: shares are compared in 1/10 000ths.
const BUCKETS: u64 = 10_000;

/// Whether a scene belongs to the validation split (`val_frac` of scenes, by a seeded hash).
pub fn is_val_scene(scene_id: &str, val_frac: f64, seed: u64) -> bool {
    ((fnv1a64(scene_id.as_bytes(), seed) % BUCKETS) as f64) < val_frac * BUCKETS as f64
}

/// The fold (0..`folds`) of a scene, by the same seeded hash as [`is_val_scene`].
pub fn scene_fold(scene_id: &str, folds: usize, seed: u64) -> usize {
    (fnv1a64(scene_id.as_bytes(), seed) % folds.max(1) as u64) as usize
}

/// Splits decisions by scene into (train, validation); no scene contributes to both sides.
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
    use gvla_core::SceneFacts;

    fn decision(i: usize) -> Decision {
        Decision {
            id: format!("d{i}"),
            scene_id: format!("us-{:06}", i / 4),
            region: "us".into(),
            t_s: 0.0,
            history: Vec::new(),
            future: Vec::new(),
            image_png: Vec::new(),
            facts: SceneFacts::default(),
        }
    }

    #[test]
    fn split_keeps_scenes_whole_and_is_stable() {
        let d: Vec<Decision> = (0..200).map(decision).collect();
        let (tr, va) = split_by_scene(d.clone(), 0.3, 7);
        assert_eq!(tr.len() + va.len(), 200);
        assert!(!va.is_empty() && !tr.is_empty());
        for v in &va {
            assert!(tr.iter().all(|t| t.scene_id != v.scene_id));
        }
        assert_eq!(split_by_scene(d, 0.3, 7).0, tr);
    }

    #[test]
    fn folds_and_split_use_the_seeded_fnv1a_of_the_scene_id() {
        // Pinned values (computed independently): the demo's splits, and so Table I, depend
        // on this exact rule.
        assert_eq!(fnv1a64(b"us-000042", 3), 0xe2cc_5c5d_5967_f10f);
        assert_eq!(scene_fold("us-000042", 5, 3), 3);
        // Bucket 5423 of 10 000.
        assert!(is_val_scene("us-000042", 0.5424, 3));
        assert!(!is_val_scene("us-000042", 0.5423, 3));
        assert_eq!(scene_fold("x", 0, 1), 0);
    }
}
