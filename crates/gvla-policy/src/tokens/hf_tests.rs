//! The Hugging Face `tokenizer.json`: the committed fixture is what [`to_hf_json`] writes
//! today, and Python `tokenizers` (its output committed by `scripts/hf/check_tokenizer.py`)
//! encodes each chain of thought to the ids of [`Tokenizer::encode_text`].

use super::hf::to_hf_json;
use crate::testutil::synthetic;
use crate::tokens::cot::label_cot;
use crate::tokens::tokenizer::Tokenizer;
use serde_json::Value;
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf_tokenizer")
}

/// A tokenizer fitted on the chains of thought of synthetic decisions, and texts to encode
/// (those chains, and one with capitals and a word outside the vocabulary).
fn fitted() -> (Tokenizer, Vec<String>) {
    let mut texts: Vec<String> = synthetic(12, 3, 16).iter().map(label_cot).collect();
    let tok = Tokenizer::fit(8, texts.iter().map(String::as_str));
    texts.push("Scene: XYLOPHONE road; move: yield.".into());
    (tok, texts)
}

#[test]
fn python_tokenizers_encodes_a_chain_of_thought_to_the_rust_ids() {
    let (tok, texts) = fitted();
    let dir = fixture_dir();
    let json = to_hf_json(&tok);
    if std::env::var_os("GVLA_WRITE_FIXTURES").is_some() {
        let pretty = |v: &Value| serde_json::to_string_pretty(v).unwrap() + "\n";
        std::fs::write(dir.join("tokenizer.json"), pretty(&json)).unwrap();
        std::fs::write(dir.join("texts.json"), pretty(&serde_json::json!(texts))).unwrap();
        return;
    }
    let read = |name: &str| -> Value {
        serde_json::from_slice(&std::fs::read(dir.join(name)).unwrap()).unwrap()
    };
    assert_eq!(
        json,
        read("tokenizer.json"),
        "the fixture is stale: regenerate it"
    );
    let py = read("python_ids.json");
    let py = py.as_array().unwrap();
    assert_eq!(py.len(), texts.len());
    for (row, text) in py.iter().zip(&texts) {
        assert_eq!(row["text"].as_str().unwrap(), text);
        let ids: Vec<u32> = serde_json::from_value(row["ids"].clone()).unwrap();
        assert_eq!(ids, tok.encode_text(text), "{text}");
    }
    assert!(tok
        .encode_text(&texts[texts.len() - 1])
        .contains(&super::tokenizer::UNK));
}

#[test]
fn a_checkpoint_carries_hugging_face_keys_and_files_and_older_ones_still_load() {
    use crate::vla::micro_vla::{GVLA_TOKENIZER_FILE, MODEL_TYPE, TOKENIZER_FILE};
    let data = synthetic(24, 8, 16);
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m");
    let cfg = crate::TrainConfig {
        epochs: 1,
        ..crate::TrainConfig::tiny()
    };
    let h = gvla_core::Horizons::default();
    crate::train_base(
        &cfg,
        &h,
        &data[..16],
        &data[16..],
        &m,
        &gvla_core::NoProgress,
    )
    .unwrap();
    let read = |name: &str| -> Value {
        serde_json::from_slice(&std::fs::read(m.join(name)).unwrap()).unwrap()
    };
    let config = read("config.json");
    assert_eq!(config["model_type"], MODEL_TYPE);
    assert_eq!(config["architectures"][0], "GvlaMicroVla");
    let hf = read(TOKENIZER_FILE);
    assert_eq!(hf["model"]["type"], "WordLevel");
    let loaded = crate::MicroVla::load(&m).unwrap();
    let n = loaded.tokenizer().vocab_size();
    assert_eq!(hf["model"]["vocab"].as_object().unwrap().len(), n);
    // The layout before the Hugging Face files: our vocabulary in tokenizer.json, no keys.
    std::fs::rename(m.join(GVLA_TOKENIZER_FILE), m.join(TOKENIZER_FILE)).unwrap();
    let mut old = config.clone();
    old.as_object_mut().unwrap().remove("model_type");
    old.as_object_mut().unwrap().remove("architectures");
    std::fs::write(m.join("config.json"), old.to_string()).unwrap();
    assert_eq!(
        crate::MicroVla::load(&m).unwrap().tokenizer(),
        loaded.tokenizer()
    );
}
