//! Fuzz target (property-based): the interchange reader of `gvla data import`
//! (`poses.csv`, `frames.csv`, `meta.json`, the frame images). Damaged inputs (bit flips,
//! truncations, inserted bytes and parser-hostile tokens) must give `Ok` or a typed
//! `DataError`, never a panic; an `Ok` import must reload; valid scenes round-trip.
//! Case counts: `gvla_fuzz` (crates/gvla-fuzz) (`GVLA_FUZZ_CASES` for a long run).
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test code: a panic is a failure.

use gvla_fuzz as fuzz;

use gvla_data::{import_logs, load_decisions, DataError, ImportConfig};
use proptest::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

/// Files of one scene, by name; `speed` and `secs` vary the valid scene.
fn scene_files(speed: f64, secs: f64, pose_hz: f64) -> Vec<(String, Vec<u8>)> {
    let mut poses = String::from("t,x,y,heading\n");
    for i in 0..=(secs * pose_hz).round() as usize {
        let t = i as f64 / pose_hz;
        let yaw = 0.02 * t;
        writeln!(poses, "{t:.4},{:.4},{:.4},{yaw:.5}", speed * t, 0.1 * t * t).unwrap();
    }
    let mut files = vec![("poses.csv".to_string(), poses.into_bytes())];
    let mut frames = String::from("t,path\n");
    for k in 0..=(secs * 4.0) as usize {
        writeln!(frames, "{:.2},f{}.png", k as f64 / 4.0, k % 2).unwrap();
    }
    files.push(("frames.csv".into(), frames.into_bytes()));
    for k in 0..2u8 {
        let img = image::RgbImage::from_pixel(8, 6, image::Rgb([40 * k, 90, 200]));
        files.push((format!("f{k}.png"), gvla_data::encode_png(&img).unwrap()));
    }
    let meta = br#"{"region": "de", "tags": {"weather": "rain", "n": [1, 2.5]}}"#;
    files.push(("meta.json".into(), meta.to_vec()));
    files
}

fn config() -> ImportConfig {
    ImportConfig {
        image_width: 8,
        image_height: 8,
        ..ImportConfig::default()
    }
}

/// Writes the scene under `from/scene-a` and imports it into `out`.
fn import(files: &[(String, Vec<u8>)], root: &Path) -> Result<usize, DataError> {
    let (from, out) = (root.join("from"), root.join("out"));
    let scene = from.join("scene-a");
    std::fs::create_dir_all(&scene).unwrap();
    for (name, bytes) in files {
        std::fs::write(scene.join(name), bytes).unwrap();
    }
    let meta = import_logs(&from, &out, &config())?;
    // Whatever was accepted was written whole and reads back as written.
    let back = load_decisions(&out).expect("an accepted import reloads");
    assert_eq!(back.decisions.len(), meta.decisions);
    assert_eq!(meta.scenes, 1);
    Ok(meta.decisions)
}

proptest! {
    #![proptest_config(fuzz::config(96))]

    #[test]
    fn damaged_interchange_files_give_ok_or_a_typed_error(
        which in 0usize..5,
        muts in fuzz::mutations(4),
    ) {
        let mut files = scene_files(8.0, 10.0, 5.0);
        let k = which % files.len();
        files[k].1 = fuzz::apply(&files[k].1, &muts);
        let root = tempfile::tempdir().unwrap();
        if let Err(e) = import(&files, root.path()) {
            let msg = e.to_string();
            prop_assert!(!msg.is_empty());
            // Errors name the input tree, never a path outside it.
            prop_assert!(!msg.contains("/etc/passwd") || msg.contains("scene-a"), "{msg}");
        }
    }

    #[test]
    fn valid_scenes_import_and_reload(
        speed in 0.0f64..30.0,
        secs in 8.5f64..14.0,
        pose_hz in 4.0f64..20.0,
    ) {
        let root = tempfile::tempdir().unwrap();
        let n = import(&scene_files(speed, secs, pose_hz), root.path())
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert!(n >= 1);
    }
}
