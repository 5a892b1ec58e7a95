//! Reliability of the command line on hostile or unlucky use (issue 13): bounded size
//! flags, a closed stdout pipe, a failed `eval` that leaves no governor behind, and a
//! `score` resume that refuses foreign shards until `--fresh`; `score --shard k/n` parts
//! that read as the unsharded table and a rerun that keeps a finished part (issue 16);
//! `data export --format lerobot` and back.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Output, Stdio};

fn gvla(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Fails on a panic or exit status 101, whatever else the command did.
fn no_panic(o: &Output) {
    let t = text(o);
    assert!(
        o.status.code() != Some(101) && !t.contains("panicked"),
        "{t}"
    );
}

#[test]
fn size_flags_have_bounds_and_a_clear_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    for (flag, args) in [
        (
            "--hidden",
            &["governor", "bench", "--hidden", "1000000000000"][..],
        ),
        ("--d", &["governor", "bench", "--d", "0"]),
        (
            "--d",
            &["governor", "synth", "--out", "x.parquet", "--d", "99999999"],
        ),
        (
            "--synthetic",
            &["eval", "--synthetic", "99999999999", "--out", "o"],
        ),
    ] {
        let o = gvla(args, dir.path());
        no_panic(&o);
        let t = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {t}");
        assert!(t.contains(flag) && t.contains(".."), "{args:?}: {t}");
    }
}

#[test]
fn a_closed_stdout_pipe_ends_the_command_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args([
            "governor", "bench", "--d", "8", "--hidden", "4", "--iters", "10",
        ])
        .current_dir(dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The reader goes away before the first line (as `| head -0` would).
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    no_panic(&o);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
}

#[test]
fn a_failed_eval_leaves_no_trained_governor() {
    let dir = tempfile::tempdir().unwrap();
    let o = gvla(
        &[
            "eval",
            "--synthetic",
            "600",
            "--synthetic-d",
            "8",
            "--bootstrap",
            "0",
            "--quiet",
            "--de-cal",
            "missing.parquet",
            "--out",
            "out",
        ],
        dir.path(),
    );
    no_panic(&o);
    assert!(!o.status.success());
    assert!(text(&o).contains("missing.parquet"), "{}", text(&o));
    assert!(
        !dir.path().join("out/governor").exists(),
        "a failed eval left a governor as if it had finished"
    );
}

#[test]
fn score_refuses_foreign_shards_until_fresh() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let o = gvla(&["sim", "--scenes", "2", "--out", "data", "--quiet"], d);
    assert!(o.status.success(), "{}", text(&o));
    // Shards a different run left (its manifest from an older layout), and a temp file
    // of a killed write beside the table.
    std::fs::create_dir_all(d.join("s.parquet.parts")).unwrap();
    std::fs::write(
        d.join("s.parquet.parts/manifest.json"),
        br#"{"policy":"x"}"#,
    )
    .unwrap();
    std::fs::write(d.join(".tmp-4294967294-killed"), b"half").unwrap();
    let score = |extra: &[&str]| {
        let mut args = vec![
            "score",
            "--policy",
            "constant-velocity",
            "--data",
            "data",
            "--out",
            "s.parquet",
            "--max",
            "6",
            "--no-progress",
        ];
        args.extend_from_slice(extra);
        gvla(&args, d)
    };
    let refused = score(&[]);
    no_panic(&refused);
    assert!(!refused.status.success());
    let t = text(&refused);
    assert!(
        t.contains("s.parquet.parts") && t.contains("--fresh"),
        "{t}"
    );
    assert!(!d.join("s.parquet").exists());
    let fresh = score(&["--fresh"]);
    assert!(fresh.status.success(), "{}", text(&fresh));
    assert!(d.join("s.parquet").exists() && !d.join("s.parquet.parts").exists());
    assert!(
        !d.join(".tmp-4294967294-killed").exists(),
        "stale temp file kept"
    );
}

/// A dataset folder whose `meta.json` is valid and whose table is not Parquet.
fn corrupt_dataset(dir: &Path) {
    let o = gvla(&["sim", "--scenes", "1", "--out", "good", "--quiet"], dir);
    assert!(o.status.success(), "{}", text(&o));
    std::fs::create_dir_all(dir.join("corrupt")).unwrap();
    std::fs::copy(dir.join("good/meta.json"), dir.join("corrupt/meta.json")).unwrap();
    let table = std::fs::read(dir.join("good/decisions.parquet")).unwrap();
    std::fs::write(
        dir.join("corrupt/decisions.parquet"),
        &table[..table.len() / 2],
    )
    .unwrap();
    std::fs::write(dir.join("bad.json"), b"{\"scene_s\": ").unwrap();
    std::fs::write(dir.join("unknown.json"), b"{\"no_such_field\": 1}").unwrap();
    std::fs::write(dir.join("scored.parquet"), b"PAR1 not really PAR1").unwrap();
    // Fuzz crash 2 (BENCHMARKS.md, Reliability): case 3 577 of gvla-data's
    // `damaged_scored_parquet_is_ok_or_a_typed_error` (GVLA_FUZZ_CASES=3600, seed 13), a data
    // page asking for an absent dictionary, on which the parquet crate asserts.
    let damaged = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../gvla-data/tests/fixtures/damaged_dict_page_scored.parquet"
    );
    std::fs::copy(damaged, dir.join("damaged.parquet")).unwrap();
}

#[test]
fn no_bad_invocation_panics_or_exits_101() {
    let dir = tempfile::tempdir().unwrap();
    corrupt_dataset(dir.path());
    let table: &[&[&str]] = &[
        &["--bogus"],
        &["no-such-command"],
        &["sim", "--scenes", "abc", "--out", "o"],
        &[
            "sim",
            "--scenes",
            "1",
            "--out",
            "/proc/no/such/dir",
            "--quiet",
        ],
        &["sim", "--config", "missing.json", "--out", "o"],
        &["sim", "--config", "bad.json", "--out", "o"],
        &["sim", "--config", "unknown.json", "--out", "o"],
        &["data", "stats", "missing"],
        &["data", "stats", "corrupt"],
        &["data", "show", "corrupt"],
        &["data", "import", "--from", "missing", "--out", "o"],
        &["data", "import", "--from", "corrupt", "--out", "o"],
        &[
            "train", "base", "--data", "missing", "--out", "m", "--preset", "tiny",
        ],
        &[
            "train", "base", "--data", "corrupt", "--out", "m", "--preset", "tiny",
        ],
        &[
            "train", "base", "--data", "good", "--out", "m", "--config", "bad.json",
        ],
        &[
            "train", "reasoner", "--data", "good", "--out", "r", "--base", "missing",
        ],
        &["train", "mean", "--data", "corrupt", "--out", "mean.json"],
        &[
            "score",
            "--policy",
            "constant-velocity",
            "--data",
            "corrupt",
            "--out",
            "s.parquet",
        ],
        &[
            "score",
            "--policy",
            "missing",
            "--data",
            "good",
            "--out",
            "s.parquet",
        ],
        &[
            "score",
            "--policy",
            "bad.json",
            "--data",
            "good",
            "--out",
            "s.parquet",
        ],
        &[
            "governor",
            "train",
            "--scored",
            "scored.parquet",
            "--out",
            "g",
        ],
        &[
            "governor",
            "train",
            "--scored",
            "missing.parquet",
            "--out",
            "g",
        ],
        &[
            "governor",
            "train",
            "--scored",
            "damaged.parquet",
            "--out",
            "g",
        ],
        &[
            "governor",
            "calibrate",
            "--governor",
            "missing",
            "--scored",
            "scored.parquet",
        ],
        &[
            "eval",
            "--train",
            "scored.parquet",
            "--test",
            "scored.parquet",
            "--out",
            "e",
        ],
        &["serve", "--policy", "missing", "--governor", "missing"],
        &[
            "serve",
            "--policy",
            "good",
            "--governor",
            "good",
            "--addr",
            "not-an-address",
        ],
        &[
            "closed-loop",
            "--policy",
            "missing",
            "--governor",
            "missing",
            "--out",
            "c",
        ],
        &["explain", "--policy", "missing", "--data", "corrupt"],
        &["demo", "--config", "bad.json", "--out", "d"],
    ];
    for args in table {
        let o = gvla(args, dir.path());
        no_panic(&o);
        assert!(!o.status.success(), "{args:?} succeeded: {}", text(&o));
    }
}

#[test]
fn two_score_shards_read_as_the_unsharded_table_and_a_rerun_keeps_a_part() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let o = gvla(&["sim", "--scenes", "4", "--out", "data", "--quiet"], d);
    assert!(o.status.success(), "{}", text(&o));
    let score = |out: &str, shard: Option<&str>| {
        let mut args = vec![
            "score",
            "--policy",
            "constant-velocity",
            "--data",
            "data",
            "--out",
            out,
            "--no-progress",
        ];
        if let Some(s) = shard {
            args.extend_from_slice(&["--shard", s]);
        }
        let o = gvla(&args, d);
        no_panic(&o);
        assert!(o.status.success(), "{}", text(&o));
        text(&o)
    };
    score("whole.parquet", None);
    score("parts", Some("0/2"));
    score("parts", Some("1/2"));
    let rerun = score("parts", Some("1/2"));
    assert!(rerun.contains("already scored"), "{rerun}");
    let rows = |p: &str| {
        let mut r: Vec<_> = gvla_data::read_scored(&d.join(p))
            .unwrap()
            .into_iter()
            .map(gvla_data::ScoredDecision::untimed)
            .collect();
        r.sort_by(|a, b| a.decision_id.cmp(&b.decision_id));
        r
    };
    let (whole, parts) = (rows("whole.parquet"), rows("parts"));
    assert_eq!(whole.len(), 4 * 13);
    assert_eq!(parts, whole);
    // One part alone is an incomplete table.
    std::fs::remove_file(d.join("parts/part-00001-of-00002.parquet")).unwrap();
    let e = gvla_data::read_scored(&d.join("parts"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("incomplete sharded table"), "{e}");
}

#[test]
fn lerobot_export_and_import_through_the_cli_keep_the_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ok = |args: &[&str]| {
        let o = gvla(args, d);
        no_panic(&o);
        assert!(o.status.success(), "{}", text(&o));
    };
    ok(&["sim", "--scenes", "2", "--out", "data", "--quiet"]);
    ok(&[
        "data", "export", "--format", "lerobot", "--data", "data", "--out", "lr",
    ]);
    ok(&[
        "data", "import", "--format", "lerobot", "--from", "lr", "--out", "back",
    ]);
    let (a, b) = (
        gvla_data::load_decisions(&d.join("data")).unwrap(),
        gvla_data::load_decisions(&d.join("back")).unwrap(),
    );
    assert_eq!(a, b);
    let o = gvla(
        &[
            "data", "import", "--format", "lerobot", "--from", "data", "--out", "x",
        ],
        d,
    );
    no_panic(&o);
    assert!(
        !o.status.success() && text(&o).contains("info.json"),
        "{}",
        text(&o)
    );
}
