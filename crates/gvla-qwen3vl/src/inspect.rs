//! `gvla policy inspect`: what a user compares against transformers for their own checkpoint —
//! the preprocessed grid, the prompt's token ids and M-RoPE positions, the last prompt token's
//! final-layer hidden state (h_last^(L)) and the top logits.

use crate::model::Qwen3Vl;
use gvla_policy::PolicyError;
use image::RgbImage;
use serde::Serialize;
use std::time::Instant;

/// One token of the top logits.
#[derive(Debug, Clone, Serialize)]
pub struct TopLogit {
    pub id: u32,
    pub token: String,
    pub logit: f32,
}

/// The report of one inspected prompt.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub checkpoint: String,
    /// `(t, h, w)` in patches; `None` without an image.
    pub image_grid_thw: Option<[usize; 3]>,
    pub token_ids: Vec<u32>,
    /// M-RoPE position ids, `[t, h, w]` rows.
    pub position_ids: [Vec<i64>; 3],
    pub rope_delta: i64,
    pub h_last: Vec<f32>,
    pub top_logits: Vec<TopLogit>,
    pub prefill_ms: f64,
}

/// Prefills one user message (the image, then `prompt`) with the generation prompt.
pub fn inspect(
    model: &Qwen3Vl,
    image: Option<&RgbImage>,
    prompt: &str,
    top: usize,
) -> Result<Inspection, PolicyError> {
    let p = model.encode_chat(&[crate::chat::user(image.is_some(), prompt)], image)?;
    let t0 = Instant::now();
    let s = model.prefill(&p)?;
    let prefill_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut order: Vec<usize> = (0..s.last_logits.len()).collect();
    order.sort_by(|&a, &b| {
        s.last_logits[b]
            .total_cmp(&s.last_logits[a])
            .then(a.cmp(&b))
    });
    let top_logits = order
        .into_iter()
        .take(top)
        .map(|i| {
            let id = i as u32;
            Ok(TopLogit {
                id,
                token: model.detokenize_raw(id)?,
                logit: s.last_logits[i],
            })
        })
        .collect::<Result<_, PolicyError>>()?;
    Ok(Inspection {
        checkpoint: model.dir().display().to_string(),
        image_grid_thw: p.pixels.as_ref().map(|px| px.grid_thw),
        token_ids: p.ids.clone(),
        position_ids: s.positions.ids.clone(),
        rope_delta: s.positions.delta,
        h_last: s.h_last()?,
        top_logits,
        prefill_ms,
    })
}
