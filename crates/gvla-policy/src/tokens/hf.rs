//! The vocabulary in the Hugging Face `tokenizers` format (`tokenizer.json` of a
//! checkpoint): a WordLevel model over the same ids — the six special tokens, one
//! `<aN>` token per waypoint code, then the words — with a lowercase normaliser and a
//! pre-tokeniser that splits on whitespace and isolates `.`, `,`, `;` and `:`, exactly
//! as [`Tokenizer::encode_text`] does. Python `tokenizers` encodes a chain of thought to
//! the ids the Rust side does (`scripts/hf/check_tokenizer.py`, checked by a test on its
//! committed output).

use crate::tokens::tokenizer::{Tokenizer, N_SPECIAL, UNK};
use serde_json::{json, Map, Value};

/// The special tokens' strings, by id (`PAD`, `FAST`, `SLOW`, `ACT`, `EOS`, `UNK`).
pub const SPECIAL_TOKENS: [&str; N_SPECIAL as usize] =
    ["<pad>", "<fast>", "<slow>", "<act>", "<eos>", "<unk>"];

/// `tok` as a Hugging Face `tokenizers` JSON document.
pub fn to_hf_json(tok: &Tokenizer) -> Value {
    let mut vocab = Map::new();
    for (id, s) in SPECIAL_TOKENS.iter().enumerate() {
        vocab.insert((*s).to_string(), json!(id));
    }
    for code in 0..tok.n_codes {
        vocab.insert(format!("<a{code}>"), json!(tok.action_token(code)));
    }
    let base = tok.word_range().start;
    for (i, w) in tok.words.iter().enumerate() {
        // A word that spells a special or action token keeps the earlier id; the
        // templated vocabulary never holds one (words have no angle brackets).
        vocab.entry(w.clone()).or_insert(json!(base + i as u32));
    }
    let added: Vec<Value> = SPECIAL_TOKENS
        .iter()
        .enumerate()
        .map(|(id, s)| {
            json!({"id": id, "content": s, "single_word": false, "lstrip": false,
                   "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "WhitespaceSplit"},
            {"type": "Split", "pattern": {"Regex": "[.,;:]"}, "behavior": "Isolated",
             "invert": false}
        ]},
        "post_processor": null,
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab,
                  "unk_token": SPECIAL_TOKENS[UNK as usize]}
    })
}
