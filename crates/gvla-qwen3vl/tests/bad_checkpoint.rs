//! Damaged checkpoint directories get an error naming the file and the field or tensor, never a
//! panic; half-precision weights load (converted to f32).
#![allow(clippy::unwrap_used)] // Test helpers: a panic is a test failure.

use candle_core::{DType, Device, Tensor};
use gvla_qwen3vl::{user, Qwen3Vl};
use std::collections::HashMap;
use std::path::Path;

mod common;
use common::{fixture, image, max_abs};

/// A writable copy of the fixture checkpoint.
fn copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(fixture().join("checkpoint")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.path().join(e.file_name())).unwrap();
    }
    dir
}

fn err(dir: &Path) -> String {
    Qwen3Vl::load(dir).unwrap_err().to_string()
}

fn edit_config(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

const SHARD2: &str = "model-00002-of-00002.safetensors";

fn rewrite_shards(dir: &Path, f: impl Fn(&str, Tensor) -> Tensor) {
    for shard in ["model-00001-of-00002.safetensors", SHARD2] {
        let p = dir.join(shard);
        let t = candle_core::safetensors::load(&p, &Device::Cpu).unwrap();
        let t: HashMap<String, Tensor> =
            t.into_iter().map(|(k, v)| (k.clone(), f(&k, v))).collect();
        candle_core::safetensors::save(&t, &p).unwrap();
    }
}

#[test]
fn a_missing_shard_is_named_with_the_index() {
    let d = copy();
    std::fs::remove_file(d.path().join(SHARD2)).unwrap();
    let e = err(d.path());
    assert!(
        e.contains("model.safetensors.index.json") && e.contains(SHARD2),
        "{e}"
    );
}

#[test]
fn a_config_without_vision_config_is_refused_by_name() {
    let d = copy();
    edit_config(d.path(), |v| {
        v.as_object_mut().unwrap().remove("vision_config");
    });
    let e = err(d.path());
    assert!(
        e.contains("config.json") && e.contains("vision_config"),
        "{e}"
    );
}

#[test]
fn a_tokenizer_that_does_not_match_the_config_is_refused() {
    let d = copy();
    edit_config(d.path(), |v| v["image_token_id"] = serde_json::json!(9));
    let e = err(d.path());
    assert!(
        e.contains("tokenizer.json") && e.contains("image_token_id"),
        "{e}"
    );
}

#[test]
fn a_weight_of_the_wrong_dtype_or_shape_is_named_with_its_file() {
    let d = copy();
    let victim = "model.language_model.norm.weight";
    rewrite_shards(d.path(), |k, t| {
        if k == victim {
            t.to_dtype(DType::I64).unwrap()
        } else {
            t
        }
    });
    let e = err(d.path());
    assert!(
        e.contains(victim) && e.contains("I64") && e.contains(".safetensors"),
        "{e}"
    );

    let d = copy();
    edit_config(d.path(), |v| {
        v["text_config"]["intermediate_size"] = serde_json::json!(96)
    });
    let e = err(d.path());
    assert!(
        e.contains("mlp") && e.contains("shape") && e.contains(".safetensors"),
        "{e}"
    );
}

#[test]
fn bf16_weights_load_converted_to_f32_and_stay_close() {
    let d = copy();
    rewrite_shards(d.path(), |_, t| t.to_dtype(DType::BF16).unwrap());
    let img = image("image.png");
    let msgs = vec![user(true, "Plan.")];
    let run = |dir: &Path| {
        let m = Qwen3Vl::load(dir).unwrap();
        let p = m.encode_chat(&msgs, Some(&img)).unwrap();
        m.prefill(&p).unwrap().hidden
    };
    let (full, half) = (run(&fixture().join("checkpoint")), run(d.path()));
    let diff = max_abs(&full, &half);
    // bf16 rounds each weight to ~3 significant digits: close, but not the same model.
    assert!(
        diff > 0.0 && diff < 0.5,
        "bf16 vs f32 hidden states differ by {diff}"
    );
}
