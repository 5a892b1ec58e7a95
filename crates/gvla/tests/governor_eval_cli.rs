//! `gvla governor synth|train|calibrate` and `gvla eval` end to end on a tiny synthetic pair.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

mod common;

use common::gvla_ok as gvla;

#[test]
fn synth_train_calibrate_eval() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    gvla(
        &[
            "governor",
            "synth",
            "--out",
            "syn",
            "--n-train",
            "3000",
            "--n-test",
            "1500",
            "--d",
            "16",
        ],
        d,
    );
    gvla(
        &[
            "governor",
            "train",
            "--scored",
            "syn/train.parquet",
            "--out",
            "gov",
            "--epochs",
            "8",
            "--quiet",
        ],
        d,
    );
    let before: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("gov/governor.json")).unwrap()).unwrap();
    let out = gvla(
        &[
            "governor",
            "calibrate",
            "--governor",
            "gov",
            "--scored",
            "syn/test.parquet",
            "--target-rate",
            "0.2",
        ],
        d,
    );
    assert!(out.contains("activation 20.00%"), "{out}");
    let after: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("gov/governor.json")).unwrap()).unwrap();
    assert_ne!(
        before["calibration"]["threshold"],
        after["calibration"]["threshold"]
    );
    assert_eq!(after["calibration"]["method"]["method"], "rate");

    let out = gvla(
        &[
            "eval",
            "--train",
            "syn/train.parquet",
            "--test",
            "syn/test.parquet",
            "--governor",
            "gov",
            "--out",
            "rep",
            "--quiet",
        ],
        d,
    );
    assert!(
        out.contains("| Governor (ours) |") && out.contains("| Oracle |"),
        "{out}"
    );
    for f in [
        "table.md",
        "table.csv",
        "metrics.json",
        "config.json",
        "roc.svg",
        "roc.png",
        "fig2_scatter.png",
        "ade_cdf.svg",
    ] {
        assert!(d.join("rep").join(f).is_file(), "missing {f}");
    }
    // The governor's threshold calibrated at 20% activation on the test set routes 20% there.
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("rep/metrics.json")).unwrap()).unwrap();
    let gov = m["strategies"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "Governor (ours)")
        .unwrap();
    assert!((gov["activation"].as_f64().unwrap() - 0.2).abs() < 1e-9);
}

/// `--stream` (issue 16): a governor trained from the table read in batches (a whole-split
/// buffer: the in-memory run), and an evaluation whose metrics.json equals the
/// whole-table one.
#[test]
fn streamed_train_and_eval_match_the_whole_table_commands() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let synth = "governor synth --out syn --n-train 3000 --n-test 1500 --d 16";
    gvla(&synth.split(' ').collect::<Vec<_>>(), d);
    let train = "governor train --scored syn/train.parquet --epochs 3 --quiet --out";
    let mut stream = train.split(' ').collect::<Vec<_>>();
    stream.extend(["gov_s", "--stream", "--buffer-rows", "100000"]);
    gvla(&stream, d);
    let mut whole = train.split(' ').collect::<Vec<_>>();
    whole.push("gov_w");
    gvla(&whole, d);
    let json = |p: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(d.join(p)).unwrap()).unwrap()
    };
    let (s, w) = (json("gov_s/governor.json"), json("gov_w/governor.json"));
    assert_eq!(s["calibration"], w["calibration"]);
    assert_eq!(s["training"]["history"], w["training"]["history"]);
    std::fs::write(
        d.join("c.json"),
        r#"{"measure_router_cost": false, "bootstrap": 20}"#,
    )
    .unwrap();
    let eval = "eval --train syn/train.parquet --test syn/test.parquet --governor gov_w \
                --config c.json --quiet --out";
    let mut a = eval.split_whitespace().collect::<Vec<_>>();
    a.push("rep_w");
    gvla(&a, d);
    let mut b = eval.split_whitespace().collect::<Vec<_>>();
    b.extend(["rep_s", "--stream"]);
    gvla(&b, d);
    let (mut ms, mut mw) = (json("rep_s/metrics.json"), json("rep_w/metrics.json"));
    for m in [&mut ms, &mut mw] {
        m.as_object_mut().unwrap().remove("seconds");
    }
    assert_eq!(ms, mw);
}
