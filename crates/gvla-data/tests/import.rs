//! The log importer: an analytic circle logged at 30 Hz imports to its analytic waypoints;
//! bad input fails naming file and line and leaves no output.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_data::{import_logs, load_decisions, ImportConfig};
use std::fmt::Write as _;
use std::path::Path;

const R: f64 = 25.0;
const V: f64 = 12.0;

/// Writes one scene folder: a counter-clockwise circle at constant speed, frames at 10 Hz.
fn write_scene(dir: &Path, hz: f64, secs: f64) {
    std::fs::create_dir_all(dir.join("img")).unwrap();
    let mut poses = String::from("t,x,y,heading\n");
    let n = (secs * hz).round() as usize;
    for i in 0..=n {
        let t = i as f64 / hz;
        let phi = V / R * t;
        let heading = gvla_core::wrap_angle(phi + std::f64::consts::FRAC_PI_2);
        writeln!(
            poses,
            "{t:.6},{:.6},{:.6},{heading:.6}",
            R * phi.cos(),
            R * phi.sin()
        )
        .unwrap();
    }
    std::fs::write(dir.join("poses.csv"), poses).unwrap();
    let mut frames = String::from("t,path\n");
    for k in 0..=(secs * 10.0) as usize {
        let name = format!("img/{k:04}.png");
        let img = image::RgbImage::from_pixel(40, 30, image::Rgb([(k * 5 % 256) as u8, 80, 160]));
        img.save(dir.join(&name)).unwrap();
        writeln!(frames, "{:.3},{name}", k as f64 / 10.0).unwrap();
    }
    std::fs::write(dir.join("frames.csv"), frames).unwrap();
}

/// The future waypoints of `d` (period `dt` s) lie on the analytic circle, in its body frame.
fn assert_future_on_the_circle(d: &gvla_data::Decision, dt: f64) {
    let w = V / R;
    for (k, u) in d.future.iter().enumerate() {
        let tau = (k + 1) as f64 * dt;
        let (ex, ey) = (R * (w * tau).sin(), R * (1.0 - (w * tau).cos()));
        assert!(
            (u.dx - ex).hypot(u.dy - ey) < 0.01,
            "{} future {k}: {u:?}",
            d.id
        );
    }
}

#[test]
fn circle_logged_at_30hz_imports_to_analytic_waypoints() {
    let from = tempfile::tempdir().unwrap();
    write_scene(&from.path().join("scene-a"), 30.0, 20.0);
    write_scene(&from.path().join("scene-b"), 7.0, 12.0);
    std::fs::write(
        from.path().join("scene-b/meta.json"),
        r#"{"region": "de", "tags": {"weather": "rain"}}"#,
    )
    .unwrap();
    let out = tempfile::tempdir().unwrap();
    let meta = import_logs(from.path(), out.path(), &ImportConfig::default()).unwrap();
    assert_eq!(meta.region, "mixed");
    let decisions = load_decisions(out.path()).unwrap().decisions;
    let a: Vec<_> = decisions
        .iter()
        .filter(|d| d.scene_id == "scene-a")
        .collect();
    let b: Vec<_> = decisions
        .iter()
        .filter(|d| d.scene_id == "scene-b")
        .collect();
    assert_eq!(a.len(), 13);
    assert_eq!(b.len(), 5, "12 s: decisions at t = 2..6 s");
    assert!(a.iter().all(|d| d.region == "imported") && b.iter().all(|d| d.region == "de"));
    for d in &decisions {
        assert_future_on_the_circle(d, 0.25);
        assert!(
            (d.facts.ego_speed_mps - V).abs() < 0.05,
            "{}",
            d.facts.ego_speed_mps
        );
        assert!((d.facts.curvature - 1.0 / R).abs() < 1e-3);
        let img = d.image().unwrap();
        assert_eq!((img.width(), img.height()), (96, 96));
        // The frame nearest t: frame index 10·t, red channel 5·index.
        let k = (d.t_s * 10.0).round() as usize;
        assert_eq!(img.get_pixel(48, 48).0[0], (k * 5 % 256) as u8, "{}", d.id);
    }
    let tags = &meta.import.unwrap().scene_tags;
    assert_eq!(tags["scene-b"]["weather"], "rain");
}

/// Runs an import that must fail; returns its message and checks that nothing was written.
fn failing_import(from: &Path) -> String {
    let out = tempfile::tempdir().unwrap();
    let target = out.path().join("ds");
    let err = import_logs(from, &target, &ImportConfig::default())
        .unwrap_err()
        .to_string();
    assert!(
        !target.exists(),
        "a failed import left {}",
        target.display()
    );
    err
}

fn replace_line(path: &Path, line: usize, with: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[line - 1] = with.to_string();
    std::fs::write(path, lines.join("\n")).unwrap();
}

#[test]
fn nan_in_poses_names_file_and_line() {
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 30.0, 20.0);
    replace_line(&scene.join("poses.csv"), 101, "3.333333,NaN,1.0,0.5");
    let err = failing_import(from.path());
    assert!(
        err.contains("poses.csv") && err.contains("line 101") && err.contains("`x`"),
        "{err}"
    );
}

#[test]
fn non_increasing_time_names_file_and_line() {
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 30.0, 20.0);
    replace_line(&scene.join("poses.csv"), 51, "1.0,0.0,0.0,0.0");
    let err = failing_import(from.path());
    assert!(
        err.contains("poses.csv") && err.contains("line 51") && err.contains("not after"),
        "{err}"
    );
}

#[test]
fn missing_frame_file_names_file_and_line() {
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 30.0, 20.0);
    // Frame at t = 5.0 s (line 52 of frames.csv) is used by the decision at t = 5 s.
    std::fs::remove_file(scene.join("img/0050.png")).unwrap();
    let err = failing_import(from.path());
    assert!(
        err.contains("frames.csv") && err.contains("line 52") && err.contains("0050.png"),
        "{err}"
    );
}

#[test]
fn frames_too_far_from_a_decision_are_reported() {
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 30.0, 20.0);
    std::fs::write(
        scene.join("frames.csv"),
        "t,path\n0.0,img/0000.png\n19.0,img/0190.png\n",
    )
    .unwrap();
    let err = failing_import(from.path());
    assert!(
        err.contains("frames.csv") && err.contains("missing frame"),
        "{err}"
    );
}

#[test]
fn too_slow_log_and_bad_header_are_refused() {
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("s");
    write_scene(&scene, 2.0, 20.0);
    let err = failing_import(from.path());
    assert!(
        err.contains("exceeds the limit of 0.3 s") && err.contains("line 3"),
        "{err}"
    );
    write_scene(&scene, 30.0, 20.0);
    replace_line(&scene.join("poses.csv"), 1, "time,x,y,yaw");
    let err = failing_import(from.path());
    assert!(err.contains("header") && err.contains("line 1"), "{err}");
}

#[test]
fn a_2hz_log_imports_with_its_own_t_s() {
    // NAVSIM / OpenScene: poses at 2 Hz, so t_s = 0.5 s (H_past = 5 over 2 s, H = 12 over
    // 6 s); the default gap limit follows t_s (max(0.3, 1.2 · 0.5) = 0.6 s).
    let from = tempfile::tempdir().unwrap();
    write_scene(&from.path().join("s"), 2.0, 20.0);
    let cfg = ImportConfig {
        horizons: gvla_core::Horizons {
            dt_s: 0.5,
            future_steps: 12,
            history_s: 2.0,
            stride_s: 1.0,
        },
        ..ImportConfig::default()
    };
    assert_eq!(cfg.pose_gap_limit(), 0.6);
    let out = tempfile::tempdir().unwrap();
    let meta = import_logs(from.path(), out.path(), &cfg).unwrap();
    assert_eq!(meta.horizons, cfg.horizons);
    let ds = load_decisions(out.path()).unwrap();
    assert_eq!(ds.decisions.len(), 13, "20 s: decisions at t = 2..14 s");
    for d in &ds.decisions {
        assert_eq!((d.history.len(), d.future.len()), (5, 12));
        assert_future_on_the_circle(d, 0.5);
    }
    // An explicit limit below the log's period refuses it, naming the limit.
    let tight = ImportConfig {
        max_pose_gap_s: Some(0.4),
        ..cfg
    };
    let err = import_logs(from.path(), &out.path().join("x"), &tight).unwrap_err();
    assert!(err.to_string().contains("limit of 0.4 s"), "{err}");
}

#[test]
fn quoted_csv_fields_are_read() {
    // RFC 4180: a quoted path may hold a comma; quoted numbers read as numbers.
    let from = tempfile::tempdir().unwrap();
    let scene = from.path().join("q");
    write_scene(&scene, 10.0, 10.0);
    let frames = scene.join("frames.csv");
    let text = std::fs::read_to_string(&frames).unwrap();
    std::fs::rename(scene.join("img/0000.png"), scene.join("img/a,b.png")).unwrap();
    let text = text.replacen("0.000,img/0000.png", "\"0.000\",\"img/a,b.png\"", 1);
    assert!(text.contains("a,b"));
    std::fs::write(&frames, text).unwrap();
    let out = tempfile::tempdir().unwrap();
    let meta = import_logs(from.path(), out.path(), &ImportConfig::default()).unwrap();
    assert_eq!(meta.decisions, 3, "10 s: decisions at t = 2..4 s");
}
