//! Dataset round trip, determinism and bad-input errors.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_core::NoProgress;
use gvla_data::{
    load_decisions, simulate_to_dir, write_dataset, DataError, Dataset, Region, SimConfig,
    DECISIONS_FILE, META_FILE,
};

#[test]
fn round_trip_and_byte_identical_for_a_seed() {
    let cfg = SimConfig::default();
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let meta = simulate_to_dir(&cfg, Region::De, 6, 7, a.path(), &NoProgress).unwrap();
    simulate_to_dir(&cfg, Region::De, 6, 7, b.path(), &NoProgress).unwrap();
    for f in [META_FILE, DECISIONS_FILE] {
        let (x, y) = (
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
        );
        assert!(x == y, "{f} differs between two runs with the same seed");
    }
    let Dataset {
        meta: read_meta,
        decisions,
    } = load_decisions(a.path()).unwrap();
    assert_eq!(read_meta, meta);
    assert_eq!(decisions.len(), meta.decisions);
    assert_eq!(decisions.len(), 6 * 13);
    let d = &decisions[3];
    assert_eq!(d.history.len(), 9);
    assert_eq!(d.future.len(), 24);
    assert_eq!(d.history[0], gvla_core::Waypoint::ZERO);
    let img = d.image().unwrap();
    assert_eq!((img.width(), img.height()), (96, 96));
    // Rewriting what was read gives the same table.
    let c = tempfile::tempdir().unwrap();
    write_dataset(c.path(), &read_meta, &decisions).unwrap();
    let again = load_decisions(c.path()).unwrap().decisions;
    assert_eq!(again, decisions);
    // A different seed gives different data.
    let e = tempfile::tempdir().unwrap();
    simulate_to_dir(&cfg, Region::De, 6, 8, e.path(), &NoProgress).unwrap();
    assert_ne!(
        std::fs::read(a.path().join(DECISIONS_FILE)).unwrap(),
        std::fs::read(e.path().join(DECISIONS_FILE)).unwrap()
    );
}

#[test]
fn truncated_parquet_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    simulate_to_dir(
        &SimConfig::default(),
        Region::Us,
        2,
        1,
        dir.path(),
        &NoProgress,
    )
    .unwrap();
    let p = dir.path().join(DECISIONS_FILE);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_decisions(dir.path()).unwrap_err();
    assert!(matches!(err, DataError::Parquet { .. }), "{err}");
    assert!(err.to_string().contains("decisions.parquet"), "{err}");
}

#[test]
fn wrong_schema_version_and_missing_meta_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    simulate_to_dir(
        &SimConfig::default(),
        Region::Us,
        1,
        1,
        dir.path(),
        &NoProgress,
    )
    .unwrap();
    let m = dir.path().join(META_FILE);
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace("\"schema_version\": 1", "\"schema_version\": 99");
    std::fs::write(&m, text).unwrap();
    let err = load_decisions(dir.path()).unwrap_err();
    assert!(err.to_string().contains("schema_version 99"), "{err}");
    std::fs::remove_file(&m).unwrap();
    let err = load_decisions(dir.path()).unwrap_err();
    assert!(err.to_string().contains("meta.json"), "{err}");
}

#[test]
fn a_refused_write_keeps_the_previous_dataset() {
    let dir = tempfile::tempdir().unwrap();
    simulate_to_dir(
        &SimConfig::default(),
        Region::Us,
        2,
        1,
        dir.path(),
        &NoProgress,
    )
    .unwrap();
    let Dataset {
        meta,
        mut decisions,
    } = load_decisions(dir.path()).unwrap();
    decisions[5].future.pop();
    let err = write_dataset(dir.path(), &meta, &decisions).unwrap_err();
    assert!(
        err.to_string().contains("row 5") && err.to_string().contains("future"),
        "{err}"
    );
    let again = load_decisions(dir.path()).unwrap().decisions;
    assert_eq!(again.len(), meta.decisions);
    // No temp files are left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}
