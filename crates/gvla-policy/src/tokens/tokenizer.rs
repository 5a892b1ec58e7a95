//! The micro VLA's vocabulary: special tokens, one token per waypoint code, and a
//! word-level vocabulary for the templated chains of thought. Saved as `tokenizer.json`.

use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

pub const PAD: u32 = 0;
/// l_b: "drive" (waypoints directly).
pub const FAST: u32 = 1;
/// l_s: "think, then drive".
pub const SLOW: u32 = 2;
/// Ends the chain of thought; waypoint tokens follow.
pub const ACT: u32 = 3;
/// Reserved (end of sequence); generation ends by the grammar instead.
#[allow(dead_code)]
pub const EOS: u32 = 4;
pub const UNK: u32 = 5;
pub(crate) const N_SPECIAL: u32 = 6;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tokenizer {
    pub n_codes: u32,
    pub words: Vec<String>,
}

/// Splits text into words, with `.`, `,`, `;` and `:` as tokens of their own.
fn split_words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split_whitespace().flat_map(|w| {
        let mut parts = Vec::new();
        let mut cur = String::new();
        for ch in w.chars() {
            if matches!(ch, '.' | ',' | ';' | ':') {
                if !cur.is_empty() {
                    parts.push(std::mem::take(&mut cur));
                }
                parts.push(ch.to_string());
            } else {
                cur.extend(ch.to_lowercase());
            }
        }
        if !cur.is_empty() {
            parts.push(cur);
        }
        parts
    })
}

impl Tokenizer {
    /// Vocabulary of every word in `texts` (sorted, so the same texts give the same ids).
    pub fn fit<'a>(n_codes: u32, texts: impl Iterator<Item = &'a str>) -> Self {
        let words: BTreeSet<String> = texts.flat_map(split_words).collect();
        Self {
            n_codes,
            words: words.into_iter().collect(),
        }
    }

    pub fn vocab_size(&self) -> usize {
        (N_SPECIAL + self.n_codes) as usize + self.words.len()
    }

    pub fn action_token(&self, code: u32) -> u32 {
        N_SPECIAL + code
    }

    /// The waypoint code of a token, if it is an action token.
    pub fn code_of(&self, token: u32) -> Option<u32> {
        (token >= N_SPECIAL && token < N_SPECIAL + self.n_codes).then(|| token - N_SPECIAL)
    }

    /// Token id range of the action tokens.
    pub fn action_range(&self) -> std::ops::Range<u32> {
        N_SPECIAL..N_SPECIAL + self.n_codes
    }

    /// Token id range of the words.
    pub fn word_range(&self) -> std::ops::Range<u32> {
        let start = N_SPECIAL + self.n_codes;
        start..start + self.words.len() as u32
    }

    pub fn encode_text(&self, text: &str) -> Vec<u32> {
        let base = N_SPECIAL + self.n_codes;
        split_words(text)
            .map(|w| match self.words.binary_search(&w) {
                Ok(i) => base + i as u32,
                Err(_) => UNK,
            })
            .collect()
    }

    /// Joins word tokens back into text; `None` if a token is not a word.
    pub fn decode_text(&self, tokens: &[u32]) -> Option<String> {
        let base = N_SPECIAL + self.n_codes;
        let mut out = String::new();
        for &t in tokens {
            let w = self.words.get(t.checked_sub(base)? as usize)?;
            let glue = matches!(w.as_str(), "." | "," | ";" | ":");
            if !out.is_empty() && !glue {
                out.push(' ');
            }
            out.push_str(w);
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_round_trips_and_ranges_do_not_overlap() {
        let texts = ["scene: urban road, 2 lanes. move: stop; lead brakes."];
        let tok = Tokenizer::fit(10, texts.iter().copied());
        let ids = tok.encode_text(texts[0]);
        assert!(ids.iter().all(|&i| tok.word_range().contains(&i)));
        assert_eq!(tok.decode_text(&ids).unwrap(), texts[0]);
        assert_eq!(tok.encode_text("zebra")[0], UNK);
        assert_eq!(tok.code_of(tok.action_token(9)), Some(9));
        assert_eq!(tok.code_of(tok.word_range().start), None);
        assert!(tok.decode_text(&[tok.action_token(0)]).is_none());
        assert_eq!(tok.vocab_size() as u32, tok.word_range().end);
    }
}
