//! Scene-level splits and folds: the one rule every crate uses (policy training, scoring,
//! the governor's cross-fitting and the demo's `de` calibration split), so no scene ever
//! lands on both sides of a split. A scene's side is a seeded FNV-1a 64 hash of its id,
//! stable across Rust versions and platforms. The parts of a sharded scoring run
//! ([`ScenePart`]) are folds of the same hash under their own seed.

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

/// Seed of the scene hash that deals scenes to the parts of a sharded table (fixed, so
/// every machine of a fleet deals the same slices).
pub const PART_SEED: u64 = 0x7061_7274;

/// Part `index` of `count` deterministic, scene-whole slices of a dataset (`k/n`, k in
/// 0..n): a scene is in the part [`scene_fold`] deals it with [`PART_SEED`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScenePart {
    pub index: usize,
    pub count: usize,
}

impl ScenePart {
    /// Part `index` of `count`; refused unless `index < count`.
    pub fn new(index: usize, count: usize) -> Result<Self, String> {
        if index >= count {
            return Err(format!(
                "part {index} of {count}: k must be in 0..n (0-based), and n ≥ 1"
            ));
        }
        Ok(Self { index, count })
    }

    /// Whether the scene belongs to this part.
    pub fn contains(&self, scene_id: &str) -> bool {
        scene_fold(scene_id, self.count, PART_SEED) == self.index
    }

    /// The part's file name in its table's folder: `part-KKKKK-of-NNNNN.parquet`.
    pub fn file_name(&self) -> String {
        format!("part-{:05}-of-{:05}.parquet", self.index, self.count)
    }
}

impl std::fmt::Display for ScenePart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for ScenePart {
    type Err = String;

    /// `k/n`, e.g. `0/4` (the first of four parts).
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("`{s}`: expected k/n with 0 ≤ k < n, e.g. 0/4");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let k = k.trim().parse().map_err(|_| bad())?;
        let n = n.trim().parse().map_err(|_| bad())?;
        Self::new(k, n)
    }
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
    fn parts_parse_deal_every_scene_once_and_refuse_bad_specs() {
        let parts: Vec<ScenePart> = (0..4).map(|k| format!("{k}/4").parse().unwrap()).collect();
        for i in 0..100 {
            let id = format!("us-{i:06}");
            assert_eq!(parts.iter().filter(|p| p.contains(&id)).count(), 1);
        }
        assert!(parts
            .iter()
            .all(|p| (0..100).any(|i| p.contains(&format!("us-{i:06}")))));
        assert_eq!(parts[2].to_string(), "2/4");
        assert_eq!(parts[2].file_name(), "part-00002-of-00004.parquet");
        for bad in ["4/4", "1/0", "x/2", "3"] {
            assert!(bad.parse::<ScenePart>().is_err(), "{bad}");
        }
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
