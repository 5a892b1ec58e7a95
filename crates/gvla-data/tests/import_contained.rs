//! Contained import (issue 13): frame paths stay inside their scene folder, only regular
//! files under the size cap are read, errors never reveal what exists outside the input
//! tree, the whole `frames.csv` is validated, a short scene is an error, and `meta.json`
//! must describe the table it sits beside.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_data::{import_logs, load_decisions, ImportConfig, MAX_FRAME_BYTES};
use std::fmt::Write as _;
use std::path::Path;

/// A straight drive at 10 m/s for `secs`, poses and frames at 10 Hz.
fn write_scene(dir: &Path, secs: f64) {
    std::fs::create_dir_all(dir.join("img")).unwrap();
    let n = (secs * 10.0).round() as usize;
    let (mut poses, mut frames) = (String::from("t,x,y,heading\n"), String::from("t,path\n"));
    for k in 0..=n {
        let t = k as f64 / 10.0;
        writeln!(poses, "{t:.3},{:.3},0,0", 10.0 * t).unwrap();
        let name = format!("img/{k:04}.png");
        image::RgbImage::from_pixel(8, 6, image::Rgb([(k % 256) as u8, 9, 9]))
            .save(dir.join(&name))
            .unwrap();
        writeln!(frames, "{t:.3},{name}").unwrap();
    }
    std::fs::write(dir.join("poses.csv"), poses).unwrap();
    std::fs::write(dir.join("frames.csv"), frames).unwrap();
}

/// Points row `line` of `frames.csv` (its time kept) at `path`.
fn set_frame(scene: &Path, line: usize, path: &str) {
    let csv = scene.join("frames.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let t = lines[line - 1].split(',').next().unwrap().to_string();
    lines[line - 1] = format!("{t},{path}");
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
}

fn failing_import(from: &Path) -> String {
    let out = tempfile::tempdir().unwrap();
    let target = out.path().join("ds");
    let err = import_logs(from, &target, &ImportConfig::default())
        .unwrap_err()
        .to_string();
    assert!(!target.exists(), "a failed import left output");
    err
}

#[test]
fn frame_paths_leaving_the_scene_folder_are_refused_alike_whether_or_not_they_exist() {
    let outside = tempfile::tempdir().unwrap();
    let secret = outside.path().join("secret.png");
    image::RgbImage::new(8, 6).save(&secret).unwrap();
    let absent = outside.path().join("absent.png");
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 12.0);
    // `..` to a file that exists (FROM/up.png) and to one that does not.
    image::RgbImage::new(8, 6)
        .save(from.path().join("up.png"))
        .unwrap();
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(&secret, scene.join("img/link-secret.png")).unwrap();
        std::os::unix::fs::symlink(&absent, scene.join("img/link-absent.png")).unwrap();
        std::os::unix::fs::symlink(outside.path(), scene.join("dirlink")).unwrap();
    }
    let mut cases = vec![
        ("../up.png".to_string(), "../nothing.png".to_string()),
        (secret.display().to_string(), absent.display().to_string()),
        ("img/../../up.png".into(), "img/../../nothing.png".into()),
    ];
    if cfg!(unix) {
        cases.push(("img/link-secret.png".into(), "img/link-absent.png".into()));
        cases.push(("dirlink/secret.png".into(), "dirlink/absent.png".into()));
    }
    for (exists, missing) in cases {
        set_frame(&scene, 40, &exists);
        let a = failing_import(from.path());
        set_frame(&scene, 40, &missing);
        let b = failing_import(from.path());
        assert!(a.contains("frames.csv") && a.contains("line 40"), "{a}");
        // The two answers differ only in the path as written: nothing tells them apart.
        assert_eq!(
            a.replace(&exists, "P"),
            b.replace(&missing, "P"),
            "{a} / {b}"
        );
        for leak in ["No such file", "not found", "os error"] {
            assert!(!a.contains(leak), "{a}");
        }
    }
}

#[test]
fn a_listed_frame_that_no_decision_uses_must_still_exist_and_be_a_file() {
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 12.0);
    // The last frame (t = 12 s) is after the last decision: no decision reads it.
    let last = 12 * 10 + 2;
    std::fs::remove_file(scene.join("img/0120.png")).unwrap();
    let err = failing_import(from.path());
    assert!(
        err.contains(&format!("line {last}")) && err.contains("not found"),
        "{err}"
    );
    set_frame(&scene, last, "img");
    let err = failing_import(from.path());
    assert!(err.contains("not a regular file"), "{err}");
    // A sparse file over the cap is refused from its size, without reading it.
    let big = std::fs::File::create(scene.join("img/big.png")).unwrap();
    big.set_len(MAX_FRAME_BYTES + 1).unwrap();
    set_frame(&scene, last, "img/big.png");
    let err = failing_import(from.path());
    assert!(err.contains("byte limit"), "{err}");
}

#[test]
fn a_short_scene_among_good_ones_is_an_error_naming_it() {
    let from = tempfile::tempdir().unwrap();
    write_scene(&from.path().join("a-good"), 12.0);
    write_scene(&from.path().join("b-short"), 3.0);
    let err = failing_import(from.path());
    assert!(
        err.contains("b-short") && err.contains("too short"),
        "{err}"
    );
}

#[test]
fn meta_json_must_describe_the_table() {
    let from = tempfile::tempdir().unwrap();
    write_scene(&from.path().join("a"), 12.0);
    write_scene(&from.path().join("b"), 12.0);
    let out = tempfile::tempdir().unwrap();
    let meta = import_logs(from.path(), out.path(), &ImportConfig::default()).unwrap();
    assert_eq!(meta.scenes, 2);
    load_decisions(out.path()).unwrap();
    let path = out.path().join("meta.json");
    let good: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    for (field, value, expect) in [
        ("scenes", serde_json::json!(3), "`scenes` is 3"),
        ("image_width", serde_json::json!(64), "image size is 64×96"),
        ("region", serde_json::json!("us"), "`region` is `us`"),
    ] {
        let mut bad = good.clone();
        bad[field] = value;
        std::fs::write(&path, serde_json::to_vec(&bad).unwrap()).unwrap();
        let err = load_decisions(out.path()).unwrap_err().to_string();
        assert!(err.contains(expect), "{field}: {err}");
    }
}

#[test]
fn scene_tables_and_scene_folders_follow_the_frame_rules() {
    let outside = tempfile::tempdir().unwrap();
    write_scene(outside.path(), 9.0);
    std::fs::write(outside.path().join("meta.json"), r#"{"region": "de"}"#).unwrap();
    for file in ["poses.csv", "frames.csv", "meta.json"] {
        let from = tempfile::tempdir().unwrap();
        let scene = from.path().join("s");
        write_scene(&scene, 9.0);
        // The scene's own table linked to one outside the input tree.
        let _ = std::fs::remove_file(scene.join(file));
        std::os::unix::fs::symlink(outside.path().join(file), scene.join(file)).unwrap();
        let err = failing_import(from.path());
        assert!(
            err.contains(file) && err.contains("symbolic links"),
            "{file}: {err}"
        );
        assert!(!err.contains(&*outside.path().to_string_lossy()), "{err}");
        // A directory where the table should be is not a regular file.
        std::fs::remove_file(scene.join(file)).unwrap();
        std::fs::create_dir(scene.join(file)).unwrap();
        let err = failing_import(from.path());
        assert!(err.contains("not a regular file"), "{file}: {err}");
    }
    // A scene folder that is a link is not followed.
    let from = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(outside.path(), from.path().join("linked")).unwrap();
    let err = failing_import(from.path());
    assert!(
        err.contains("linked") && err.contains("symbolic links"),
        "{err}"
    );
}
