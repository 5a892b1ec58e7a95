//! `gvla policy inspect` on the Qwen3-VL conformance fixture: the JSON report carries the
//! tokens and grid transformers recorded; a bad checkpoint spec is a clear error.

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::Command;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scripts/qwen3vl/fixture")
}

#[test]
fn inspect_reports_what_transformers_recorded() {
    let f = fixture();
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.join("expected.json")).unwrap()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(["policy", "inspect", "--json", "--top", "3", "--prompt"])
        .arg(expected["prompt"].as_str().unwrap())
        .arg("--policy")
        .arg(format!("qwen3vl:{}", f.join("checkpoint").display()))
        .arg("--image")
        .arg(f.join("image.png"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["token_ids"], expected["input_ids"]);
    assert_eq!(r["image_grid_thw"], expected["image_grid_thw"]);
    assert_eq!(r["position_ids"], expected["position_ids"]);
    assert_eq!(r["h_last"].as_array().unwrap().len(), 64);
    assert_eq!(r["top_logits"].as_array().unwrap().len(), 3);

    let bad = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args([
            "policy",
            "inspect",
            "--prompt",
            "x",
            "--policy",
            "qwen3vl:/nonexistent/ckpt",
            "--image",
        ])
        .arg(f.join("image.png"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("/nonexistent/ckpt/config.json"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}
