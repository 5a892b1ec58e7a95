//! LeRobot v3.0: export → import keeps every decision and the metadata; a dataset LeRobot
//! wrote (the committed fixture of `scripts/lerobot/layout.py`) imports; bad input names the
//! file and the field.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_core::NoProgress;
use gvla_data::{
    export_lerobot, import_lerobot, load_decisions, read_lerobot, simulate_to_dir, ImportConfig,
    LeRobotInfo, Region, SimConfig,
};
use std::path::Path;

fn exported() -> (tempfile::TempDir, tempfile::TempDir, gvla_data::Dataset) {
    let data = tempfile::tempdir().unwrap();
    simulate_to_dir(
        &SimConfig::default(),
        Region::De,
        3,
        5,
        data.path(),
        &NoProgress,
    )
    .unwrap();
    let ds = load_decisions(data.path()).unwrap();
    let out = tempfile::tempdir().unwrap();
    export_lerobot(&ds, out.path()).unwrap();
    (data, out, ds)
}

#[test]
fn export_then_import_keeps_every_decision_and_the_metadata() {
    let (_data, lr, ds) = exported();
    let info = LeRobotInfo::read(lr.path()).unwrap();
    assert_eq!(info.codebase_version, "v3.0");
    assert_eq!(info.total_episodes, ds.meta.scenes);
    assert_eq!(info.total_frames, ds.decisions.len());
    assert_eq!(info.features["observation.state"].shape, vec![27]);
    assert_eq!(info.features["action"].shape, vec![72]);
    assert_eq!(
        info.features["observation.images.front"].shape,
        vec![96, 96, 3]
    );
    for f in [
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert!(lr.path().join(f).is_file(), "{f}");
    }
    let out = tempfile::tempdir().unwrap();
    let meta = import_lerobot(lr.path(), out.path(), &ImportConfig::default(), None).unwrap();
    let back = load_decisions(out.path()).unwrap();
    assert_eq!(meta, ds.meta);
    assert_eq!(back.meta, ds.meta);
    assert_eq!(back.decisions.len(), ds.decisions.len());
    for (a, b) in back.decisions.iter().zip(&ds.decisions) {
        assert_eq!(a, b, "decision {}", b.id);
    }
    // Exporting into a folder that holds one is refused.
    let e = export_lerobot(&ds, lr.path()).unwrap_err().to_string();
    assert!(
        e.contains("info.json") && e.contains("already exists"),
        "{e}"
    );
}

fn edit_info(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("meta/info.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
}

fn import_err(dir: &Path) -> String {
    read_lerobot(dir, &ImportConfig::default(), None)
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_datasets_are_refused_naming_the_file_and_field() {
    let (_data, lr, _) = exported();
    let d = lr.path();
    let copy = |name: &str| {
        let to = tempfile::tempdir().unwrap();
        copy_tree(d, to.path());
        assert!(to.path().join("meta/info.json").exists(), "{name}");
        to
    };
    let t = copy("version");
    edit_info(t.path(), |v| v["codebase_version"] = "v2.1".into());
    let e = import_err(t.path());
    assert!(e.contains("info.json") && e.contains("`v2.1`"), "{e}");

    let t = copy("shape");
    edit_info(t.path(), |v| {
        v["features"]["action"]["shape"] = serde_json::json!([14])
    });
    let e = import_err(t.path());
    assert!(
        e.contains("info.json") && e.contains("`action`") && e.contains("[14]"),
        "{e}"
    );

    let t = copy("video");
    edit_info(t.path(), |v| {
        v["features"]["observation.images.front"]["dtype"] = "video".into()
    });
    let e = import_err(t.path());
    assert!(
        e.contains("video features are not supported") && e.contains("re-export"),
        "{e}"
    );

    let t = copy("feature");
    edit_info(t.path(), |v| {
        v["features"]
            .as_object_mut()
            .unwrap()
            .remove("observation.state");
    });
    let e = import_err(t.path());
    assert!(
        e.contains("info.json") && e.contains("`observation.state`"),
        "{e}"
    );

    let t = copy("frames");
    edit_info(t.path(), |v| v["total_frames"] = 5.into());
    let e = import_err(t.path());
    assert!(e.contains("`total_frames` is 5"), "{e}");

    let t = copy("info");
    std::fs::remove_file(t.path().join("meta/info.json")).unwrap();
    let e = import_err(t.path());
    assert!(
        e.contains("info.json") && e.contains("not a LeRobot v3 dataset"),
        "{e}"
    );

    let t = copy("data");
    std::fs::remove_file(t.path().join("data/chunk-000/file-000.parquet")).unwrap();
    let e = import_err(t.path());
    assert!(
        e.contains("file-000.parquet") && e.contains("missing"),
        "{e}"
    );
}

/// The fixture written by `scripts/lerobot/layout.py write-fixture`: a dataset as LeRobot
/// writes it (float32 state and action, no `gvla.*` columns, two episodes).
#[test]
fn a_dataset_lerobot_wrote_imports_with_the_given_horizons() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot-v3");
    let cfg = ImportConfig {
        horizons: gvla_core::Horizons {
            dt_s: 0.5,
            history_s: 1.0,
            future_steps: 4,
            stride_s: 0.5,
        },
        default_region: "lab".into(),
        ..ImportConfig::default()
    };
    let ds = read_lerobot(&fixture, &cfg, None).unwrap();
    assert_eq!(ds.meta.source, "lerobot");
    assert_eq!((ds.meta.scenes, ds.decisions.len()), (2, 5));
    assert_eq!((ds.meta.image_width, ds.meta.image_height), (8, 6));
    let d = &ds.decisions[3];
    assert_eq!(d.scene_id, "episode-000001");
    assert_eq!(d.id, "episode-000001-000000");
    assert_eq!(d.region, "lab");
    assert_eq!(d.history.len(), 3);
    assert_eq!(d.future.len(), 4);
    // The fixture's state is 0.5 · (index + k) for value k: float32, exact at these values.
    assert_eq!(d.history[1].dx, 0.5 * (3.0 + 3.0));
    assert_eq!(d.t_s, 0.0);
    assert_eq!(d.image().unwrap().dimensions(), (8, 6));
    let out = tempfile::tempdir().unwrap();
    import_lerobot(&fixture, out.path(), &cfg, None).unwrap();
    assert_eq!(load_decisions(out.path()).unwrap().decisions, ds.decisions);
    // Other horizons do not fit its shapes.
    let e = read_lerobot(&fixture, &ImportConfig::default(), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("observation.state") && e.contains("[9]"), "{e}");
}

fn copy_tree(from: &Path, to: &Path) {
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            std::fs::create_dir_all(&dst).unwrap();
            copy_tree(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}
