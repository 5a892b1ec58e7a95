//! Crash consistency (issue 13): `gvla sim`, `gvla score`, `gvla train base` and `gvla demo` are killed
//! with SIGKILL at seeded random points; after each kill no reader accepts a half-written
//! artifact (an output that loads is the finished one), the rerun resumes to the result of
//! an uninterrupted run (identical bytes, or identical rows up to measured wall times), and
//! no temp file of the killed writer survives the rerun. Sizes are tiny so the whole test
//! takes seconds; the kill points are printed (`--nocapture`) for BENCHMARKS.md.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use gvla_data::{load_decisions, read_scored, ScoredDecision};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Kill points per command.
const KILLS: usize = 4;

fn gvla(args: &[&str], cwd: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gvla"));
    c.args(args)
        .current_dir(cwd)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

/// Runs to the end; fails with its stderr unless it succeeds.
fn run_ok(args: &[&str], cwd: &Path) -> Duration {
    let t0 = Instant::now();
    let o = gvla(args, cwd).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{args:?}: {err}");
    assert!(!err.contains("panicked"), "{err}");
    t0.elapsed()
}

/// Starts the command and SIGKILLs it after `after` (or lets it finish first).
fn kill_after(args: &[&str], cwd: &Path, after: Duration) -> bool {
    let mut child = gvla(args, cwd).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < after {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    true
}

/// Seeded kill delays in (5%, 95%) of the uninterrupted run's duration.
fn kill_points(seed: u64, total: Duration) -> Vec<Duration> {
    let mut s = seed;
    (0..KILLS)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (s >> 11) as f64 / (1u64 << 53) as f64;
            total.mul_f64(0.05 + 0.9 * u)
        })
        .collect()
}

/// Every `.tmp-*` file under `dir`.
fn temps(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(temps(&p));
        } else if e.file_name().to_string_lossy().starts_with(".tmp-") {
            out.push(p);
        }
    }
    out
}

fn bytes(p: &Path) -> Option<Vec<u8>> {
    std::fs::read(p).ok()
}

#[test]
fn killed_sim_reruns_to_identical_bytes() {
    let root = tempfile::tempdir().unwrap();
    let args = |out: &str| {
        [
            "sim", "--scenes", "12", "--seed", "5", "--out", out, "--quiet",
        ]
        .map(String::from)
    };
    let a = args("ref");
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let total = run_ok(&a, root.path());
    let reference = load_decisions(&root.path().join("ref")).unwrap();
    let ref_table = bytes(&root.path().join("ref/decisions.parquet")).unwrap();
    for (k, at) in kill_points(11, total).into_iter().enumerate() {
        let name = format!("k{k}");
        let a = args(&name);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let killed = kill_after(&a, root.path(), at);
        let out = root.path().join(&name);
        // A dataset that loads after the kill is the finished one.
        let accepted = load_decisions(&out).ok();
        if let Some(ds) = &accepted {
            assert_eq!(
                ds.decisions, reference.decisions,
                "kill {k}: a partial dataset loaded"
            );
        }
        run_ok(&a, root.path());
        assert_eq!(
            bytes(&out.join("decisions.parquet")).unwrap(),
            ref_table,
            "kill {k}"
        );
        assert_eq!(
            bytes(&out.join("meta.json")),
            bytes(&root.path().join("ref/meta.json"))
        );
        assert!(temps(&out).is_empty(), "kill {k}: {:?}", temps(&out));
        println!(
            "sim kill {k} at {at:?} of {total:?}: killed {killed}, loadable after kill {}, rerun identical",
            accepted.is_some()
        );
    }
}

/// Rows without their measured wall times (the rest must be identical).
fn untimed(rows: Vec<ScoredDecision>) -> Vec<ScoredDecision> {
    rows.into_iter().map(ScoredDecision::untimed).collect()
}

/// A tiny dataset and base policy in `root` (`data/`, `base/`).
fn tiny_inputs(root: &Path) {
    run_ok(
        &[
            "sim", "--scenes", "6", "--seed", "2", "--out", "data", "--quiet",
        ],
        root,
    );
    run_ok(
        &[
            "train",
            "base",
            "--data",
            "data",
            "--out",
            "base",
            "--preset",
            "tiny",
            "--val-frac",
            "0.5",
            "--epochs",
            "1",
            "--no-progress",
        ],
        root,
    );
}

#[test]
fn killed_score_resumes_to_identical_rows() {
    let root = tempfile::tempdir().unwrap();
    tiny_inputs(root.path());
    let args = |out: &str| {
        [
            "score",
            "--policy",
            "base",
            "--mode",
            "fast",
            "--data",
            "data",
            "--out",
            out,
            "--shard-size",
            "4",
            "--batch",
            "4",
            "--no-progress",
        ]
        .map(String::from)
    };
    let a = args("ref.parquet");
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let total = run_ok(&a, root.path());
    let reference = untimed(read_scored(&root.path().join("ref.parquet")).unwrap());
    for (k, at) in kill_points(23, total).into_iter().enumerate() {
        let name = format!("k{k}.parquet");
        let a = args(&name);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let killed = kill_after(&a, root.path(), at);
        let out = root.path().join(&name);
        let parts = root.path().join(format!("{name}.parts"));
        let shards = std::fs::read_dir(&parts).map_or(0, |d| d.count());
        let accepted = read_scored(&out).ok();
        if let Some(rows) = accepted.clone() {
            assert_eq!(
                untimed(rows),
                reference,
                "kill {k}: a partial table was read"
            );
        }
        run_ok(&a, root.path());
        assert_eq!(untimed(read_scored(&out).unwrap()), reference, "kill {k}");
        assert!(!parts.exists(), "kill {k}: shards left behind");
        assert!(
            temps(root.path()).is_empty(),
            "kill {k}: {:?}",
            temps(root.path())
        );
        println!(
            "score kill {k} at {at:?} of {total:?}: killed {killed}, {shards} shard files left, \
             table readable after kill {}, rerun identical rows",
            accepted.is_some()
        );
    }
}

#[test]
fn killed_training_resumes_to_identical_weights() {
    let root = tempfile::tempdir().unwrap();
    run_ok(
        &[
            "sim", "--scenes", "6", "--seed", "2", "--out", "data", "--quiet",
        ],
        root.path(),
    );
    let args = |out: &str| {
        [
            "train",
            "base",
            "--data",
            "data",
            "--out",
            out,
            "--preset",
            "tiny",
            "--val-frac",
            "0.5",
            "--epochs",
            "4",
            "--no-progress",
        ]
        .map(String::from)
    };
    let a = args("ref");
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let total = run_ok(&a, root.path());
    let weights = |d: &str| bytes(&root.path().join(d).join("model.safetensors"));
    let reference = weights("ref").unwrap();
    for (k, at) in kill_points(37, total).into_iter().enumerate() {
        let name = format!("k{k}");
        let a = args(&name);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let killed = kill_after(&a, root.path(), at);
        // The model directory is complete only once its report is written (last).
        let finished = root.path().join(&name).join("train_report.json").exists();
        if finished {
            assert_eq!(weights(&name).as_deref(), Some(&reference[..]), "kill {k}");
        }
        run_ok(&a, root.path());
        assert_eq!(
            weights(&name).unwrap(),
            reference,
            "kill {k}: resumed weights differ"
        );
        let dir = root.path().join(&name);
        assert!(temps(&dir).is_empty(), "kill {k}: {:?}", temps(&dir));
        println!(
            "train kill {k} at {at:?} of {total:?}: killed {killed}, finished before kill {finished}, \
             rerun identical weights"
        );
    }
}

#[test]
fn a_checkpoint_of_other_data_is_refused_naming_what_changed() {
    let root = tempfile::tempdir().unwrap();
    let r = root.path();
    run_ok(
        &[
            "sim", "--scenes", "6", "--seed", "2", "--out", "a", "--quiet",
        ],
        r,
    );
    run_ok(
        &[
            "sim", "--scenes", "6", "--seed", "9", "--out", "b", "--quiet",
        ],
        r,
    );
    let train = |data: &str| {
        gvla(
            &[
                "train",
                "base",
                "--data",
                data,
                "--out",
                "m",
                "--preset",
                "tiny",
                "--val-frac",
                "0.5",
                "--epochs",
                "3",
                "--no-progress",
            ],
            r,
        )
        .output()
        .unwrap()
    };
    assert!(train("a").status.success());
    // A finished run keeps its checkpoint; training again from other data must not resume it.
    let o = train("b");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "resumed a checkpoint of other data");
    assert!(
        err.contains("training data") && err.contains("checkpoint"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

/// A demo small enough to run five times in a test: tiny networks, one epoch each, a
/// two-scene closed loop at fixed per-tier latencies (measured ones would differ per run),
/// no latent tier (its stages alone would triple the test's time).
const TINY_DEMO: &str = r#"{
  "us_scenes": 16, "de_scenes": 10, "val_fraction": 0.25,
  "base": {"preset": "tiny", "model": {"d_model": 32, "n_layers": 1, "n_heads": 2, "mlp_ratio": 2,
           "image_size": 16, "patch": 8, "max_seq": 160},
           "epochs": 1, "min_steps": 0, "batch_size": 8, "warmup_steps": 5, "val_max": 16},
  "reasoner": {"train": {"preset": "tiny", "epochs": 1, "min_steps": 0, "batch_size": 8, "warmup_steps": 5, "val_max": 16}},
  "latent": null,
  "governor": {"epochs": 3},
  "examples": 1,
  "closed_loop": {"scenes": 2, "calib_scenes": 0, "curve_rates": [], "resamples": 50,
                  "pictures": false, "fast_ms": 10.0, "slow_ms": 30.0}
}"#;

/// A report without what a rerun measures anew: wall times, latencies, and the
/// latency-budget router (its threshold is chosen from the measured latencies).
fn untimed_json(v: &serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match v {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| {
                    !(k.contains("latency")
                        || k.ends_with("_ms")
                        || *k == "seconds"
                        || *k == "wall_s")
                })
                .map(|(k, x)| (k.clone(), untimed_json(x)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(
            a.iter()
                .filter(|x| x.get("key").and_then(Value::as_str) != Some("governor_budget"))
                .map(untimed_json)
                .collect(),
        ),
        x => x.clone(),
    }
}

/// What a finished demo in `dir` must reproduce: weights, scored rows, Table I, closed loop.
fn demo_outcome(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    // Every weight file whole (length and a 64-bit hash of all its bytes).
    for m in ["base", "fold0", "fold1", "reasoner"]
        .map(|m| format!("models/{m}/model.safetensors"))
        .into_iter()
        .chain(["governor/governor.safetensors".to_string()])
    {
        let w = bytes(&dir.join(&m)).unwrap();
        out.push(format!(
            "{m}: {} bytes, fnv {:016x}",
            w.len(),
            gvla_core::fnv1a64(&w, 0)
        ));
    }
    let mut tables: Vec<PathBuf> = std::fs::read_dir(dir.join("scored"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    tables.sort();
    for t in tables {
        let rows = untimed(read_scored(&t).unwrap());
        out.push(format!("{:?}: {rows:?}", t.file_name()));
    }
    for j in ["eval/metrics.json", "closed_loop/closed_loop.json"] {
        let v: serde_json::Value = serde_json::from_slice(&bytes(&dir.join(j)).unwrap()).unwrap();
        out.push(untimed_json(&v).to_string());
    }
    out
}

#[test]
fn killed_demo_resumes_to_identical_results() {
    let root = tempfile::tempdir().unwrap();
    std::fs::write(root.path().join("tiny.json"), TINY_DEMO).unwrap();
    let args = |out: &str| {
        [
            "demo",
            "--preset",
            "quick",
            "--config",
            "tiny.json",
            "--out",
            out,
            "--no-progress",
        ]
        .map(String::from)
    };
    let a = args("ref");
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let total = run_ok(&a, root.path());
    let reference = demo_outcome(&root.path().join("ref"));
    for (k, at) in kill_points(41, total).into_iter().enumerate() {
        let name = format!("k{k}");
        let a = args(&name);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let killed = kill_after(&a, root.path(), at);
        let dir = root.path().join(&name);
        // The closed loop is the last stage: a demo with its stage record is finished.
        let finished = dir.join("stages/closed-loop-de.json").exists();
        let cached = std::fs::read_dir(dir.join("stages")).map_or(0, |d| d.count());
        if finished {
            assert_eq!(demo_outcome(&dir), reference, "kill {k}: partial demo");
        }
        run_ok(&a, root.path());
        let got = demo_outcome(&dir);
        for (g, r) in got.iter().zip(&reference) {
            assert_eq!(g, r, "kill {k}: resumed demo differs");
        }
        assert_eq!(got.len(), reference.len());
        assert!(temps(&dir).is_empty(), "kill {k}: {:?}", temps(&dir));
        println!(
            "demo kill {k} at {at:?} of {total:?}: killed {killed}, {cached} stages cached, finished \
             before kill {finished}, rerun identical weights, rows, Table I and closed loop"
        );
    }
}
