//! Model inputs from a context: image patches (u8, resized and patchified) and history
//! features, stacked into batch tensors.

use crate::model::ModelConfig;
use candle_core::{Device, Result, Tensor};
use gvla_core::Waypoint;
use image::RgbImage;

mod resize;

/// Fixed scales that bring the history features to O(1) (dx up to ~75 m over 2 s).
const SCALE_POS_X: f64 = 0.05;
const SCALE_POS_Y: f64 = 0.5;
const SCALE_STEP_X: f64 = 0.25;
const SCALE_STEP_Y: f64 = 4.0;
const SCALE_THETA: f64 = 5.0;

/// One preprocessed context: patches `[P × patch_dim]` as bytes, history features
/// `[Hh × F]`, and the raw history (the codebook decoder needs u_{t−1|t}).
#[derive(Debug, Clone)]
pub struct Prepared {
    pub patches: Vec<u8>,
    pub history: Vec<f32>,
    pub raw_history: Vec<Waypoint>,
}

/// Resizes to `image_size`² (triangle filter) and cuts row-major patches, each patch
/// flattened row-major with RGB interleaved.
pub fn patchify(img: &RgbImage, cfg: &ModelConfig) -> Vec<u8> {
    let s = cfg.image_size as u32;
    let resized;
    let img = if img.width() == s && img.height() == s {
        img
    } else {
        resized = resize::resize_triangle(img, s, s);
        &resized
    };
    let p = cfg.patch;
    let side = cfg.image_size / p;
    let mut out = Vec::with_capacity(side * side * cfg.patch_dim());
    for py in 0..side {
        for px in 0..side {
            for y in 0..p {
                for x in 0..p {
                    let pix = img.get_pixel((px * p + x) as u32, (py * p + y) as u32);
                    out.extend_from_slice(&pix.0);
                }
            }
        }
    }
    out
}

/// History token k (k = 1..H_past−1): the waypoint u_{t−k|t} and the step from it to
/// u_{t−k+1|t}, scaled.
pub fn history_features(history: &[Waypoint], cfg: &ModelConfig) -> Vec<f32> {
    let mut out = Vec::with_capacity(cfg.history_tokens * cfg.history_features);
    for k in 1..=cfg.history_tokens {
        let w = history.get(k).copied().unwrap_or(Waypoint::ZERO);
        let nxt = history.get(k - 1).copied().unwrap_or(Waypoint::ZERO);
        let f = [
            w.dx * SCALE_POS_X,
            w.dy * SCALE_POS_Y,
            w.dtheta * SCALE_THETA,
            (nxt.dx - w.dx) * SCALE_STEP_X,
            (nxt.dy - w.dy) * SCALE_STEP_Y,
            (nxt.dtheta - w.dtheta) * SCALE_THETA * 4.0,
        ];
        out.extend(f.iter().take(cfg.history_features).map(|&v| v as f32));
    }
    out
}

pub fn prepare(img: &RgbImage, history: &[Waypoint], cfg: &ModelConfig) -> Prepared {
    Prepared {
        patches: patchify(img, cfg),
        history: history_features(history, cfg),
        raw_history: history.to_vec(),
    }
}

/// Batch tensors `[B, P, patch_dim]` (pixels mapped to [−0.5, 0.5]) and `[B, Hh, F]`.
pub fn batch_tensors(
    items: &[&Prepared],
    cfg: &ModelConfig,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let b = items.len();
    let mut px = Vec::with_capacity(b * cfg.image_tokens() * cfg.patch_dim());
    let mut hs = Vec::with_capacity(b * cfg.history_tokens * cfg.history_features);
    for it in items {
        px.extend(it.patches.iter().map(|&v| v as f32 / 255.0 - 0.5));
        hs.extend_from_slice(&it.history);
    }
    let patches = Tensor::from_vec(px, (b, cfg.image_tokens(), cfg.patch_dim()), dev)?;
    let history = Tensor::from_vec(hs, (b, cfg.history_tokens, cfg.history_features), dev)?;
    Ok((patches, history))
}
