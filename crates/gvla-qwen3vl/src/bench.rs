//! Prefill and decode speed on one prompt (`gvla policy bench`), measured as
//! `scripts/qwen3vl/bench.py` measures transformers: one user message (the image, then the
//! prompt), a prefill, then greedy decoding through the KV cache for a fixed number of tokens
//! (stop tokens ignored); medians over repeats after one warm-up run.

use crate::model::{Qwen3Vl, Sampler};
use gvla_policy::PolicyError;
use image::RgbImage;
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct Bench {
    pub prompt_tokens: usize,
    pub tokens: usize,
    pub repeats: usize,
    pub prefill_ms: f64,
    pub decode_ms_per_token: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

pub fn bench(
    model: &Qwen3Vl,
    image: &RgbImage,
    prompt: &str,
    tokens: usize,
    repeats: usize,
) -> Result<Bench, PolicyError> {
    let msgs = [crate::chat::user(true, prompt)];
    let p = model.encode_chat(&msgs, Some(image))?;
    let (mut prefill, mut decode) = (Vec::new(), Vec::new());
    for _ in 0..=repeats {
        let t0 = Instant::now();
        let mut s = model.prefill(&p)?;
        let t1 = Instant::now();
        let mut greedy = Sampler::new(0.0, 0);
        for _ in 0..tokens {
            let t = greedy.pick(&s.last_logits);
            model.step(&mut s, t)?;
        }
        prefill.push((t1 - t0).as_secs_f64() * 1e3);
        decode.push(t1.elapsed().as_secs_f64() * 1e3 / tokens.max(1) as f64);
    }
    // The first run warms up.
    Ok(Bench {
        prompt_tokens: p.ids.len(),
        tokens,
        repeats,
        prefill_ms: median(prefill.split_off(1)),
        decode_ms_per_token: median(decode.split_off(1)),
    })
}
