//! The Qwen3-VL vision tower: patch embedding (the Conv3d as one matmul, its kernel equal to its
//! stride), the learned position table resampled bilinearly (corners aligned) to the image's
//! grid, 2-D rotary, pre-LN blocks with full attention within the image, the 2×2 patch merger,
//! and the deepstack mergers whose outputs feed the first text layers.

use crate::config::{Qwen3VlConfig, VisionConfig};
use crate::nn::{act, layer_norm, LayerNorm};
use crate::rope::{apply, patch_coords, vision_cos_sin};
use crate::weights::Weights;
use candle_core::{Device, Tensor};
use candle_nn::{Linear, Module};
use gvla_policy::PolicyError;

struct Block {
    norm1: LayerNorm,
    norm2: LayerNorm,
    qkv: Linear,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
}

struct Merger {
    norm: LayerNorm,
    postshuffle: bool,
    fc1: Linear,
    fc2: Linear,
}

pub struct Vision {
    cfg: VisionConfig,
    theta: f64,
    patch_w: Tensor,
    patch_b: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    merger: Merger,
    deepstack: Vec<Merger>,
}

/// What the tower gives the decoder: one row per merged image token, and per deepstack layer
/// the features added after the matching text layer.
pub struct VisionOut {
    pub embeds: Tensor,
    pub deepstack: Vec<Tensor>,
}

fn merger(
    w: &Weights,
    prefix: &str,
    v: &VisionConfig,
    postshuffle: bool,
) -> Result<Merger, PolicyError> {
    let wide = v.hidden_size * v.spatial_merge_size * v.spatial_merge_size;
    let norm_dim = if postshuffle { wide } else { v.hidden_size };
    Ok(Merger {
        norm: LayerNorm::load(w, &format!("{prefix}.norm"), norm_dim)?,
        postshuffle,
        fc1: w.linear(&format!("{prefix}.linear_fc1"), wide, wide, true)?,
        fc2: w.linear(
            &format!("{prefix}.linear_fc2"),
            wide,
            v.out_hidden_size,
            true,
        )?,
    })
}

impl Merger {
    fn forward(&self, x: &Tensor, wide: usize) -> candle_core::Result<Tensor> {
        let x = if self.postshuffle {
            layer_norm(&x.reshape(((), wide))?, &self.norm)?
        } else {
            layer_norm(x, &self.norm)?.reshape(((), wide))?
        };
        self.fc2.forward(&self.fc1.forward(&x)?.gelu_erf()?)
    }
}

impl Vision {
    pub fn load(w: &Weights, cfg: &Qwen3VlConfig) -> Result<Self, PolicyError> {
        let v = cfg.vision_config.clone();
        let (h, p) = (v.hidden_size, v.patch_size);
        let patch_in = v.in_channels * v.temporal_patch_size * p * p;
        let pw = w.get(
            "model.visual.patch_embed.proj.weight",
            &[h, v.in_channels, v.temporal_patch_size, p, p],
        )?;
        let mut blocks = Vec::with_capacity(v.depth);
        for i in 0..v.depth {
            let b = format!("model.visual.blocks.{i}");
            blocks.push(Block {
                norm1: LayerNorm::load(w, &format!("{b}.norm1"), h)?,
                norm2: LayerNorm::load(w, &format!("{b}.norm2"), h)?,
                qkv: w.linear(&format!("{b}.attn.qkv"), h, 3 * h, true)?,
                proj: w.linear(&format!("{b}.attn.proj"), h, h, true)?,
                fc1: w.linear(&format!("{b}.mlp.linear_fc1"), h, v.intermediate_size, true)?,
                fc2: w.linear(&format!("{b}.mlp.linear_fc2"), v.intermediate_size, h, true)?,
            });
        }
        let deepstack = (0..v.deepstack_visual_indexes.len())
            .map(|j| {
                merger(
                    w,
                    &format!("model.visual.deepstack_merger_list.{j}"),
                    &v,
                    true,
                )
            })
            .collect::<Result<_, _>>()?;
        let reshape = |t: Tensor| t.reshape((h, patch_in)).map_err(crate::nn::model_err);
        Ok(Self {
            theta: cfg.vision_theta(),
            patch_w: reshape(pw)?,
            patch_b: w.get("model.visual.patch_embed.proj.bias", &[h])?,
            pos_embed: w.get(
                "model.visual.pos_embed.weight",
                &[v.num_position_embeddings, h],
            )?,
            blocks,
            merger: merger(w, "model.visual.merger", &v, false)?,
            deepstack,
            cfg: v,
        })
    }

    /// Interpolation matrix `(N, side²)`: bilinear, corners aligned, edges clamped, for the
    /// patches in merge-block order.
    fn pos_weights(
        &self,
        coords: &[(usize, usize)],
        grid: [usize; 3],
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let side = (self.cfg.num_position_embeddings as f64).sqrt() as usize;
        let taps = |idx: usize, size: usize| -> [(usize, f32); 2] {
            let src = idx as f32 * (side - 1) as f32 / (size.max(2) - 1) as f32;
            let fl = src.floor();
            let d = src - fl;
            let f = fl as usize;
            [(f.min(side - 1), 1.0 - d), ((f + 1).min(side - 1), d)]
        };
        let mut m = vec![0f32; coords.len() * side * side];
        for (n, &(r, c)) in coords.iter().enumerate() {
            for (hr, hw) in taps(r, grid[1]) {
                for (wc, ww) in taps(c, grid[2]) {
                    m[n * side * side + hr * side + wc] += hw * ww;
                }
            }
        }
        Tensor::from_vec(m, (coords.len(), side * side), dev)
    }

    fn block(
        &self,
        b: &Block,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let n = x.dim(0)?;
        let heads = self.cfg.num_heads;
        let hd = self.cfg.hidden_size / heads;
        let qkv = b
            .qkv
            .forward(&layer_norm(x, &b.norm1)?)?
            .reshape((n, 3, heads, hd))?;
        let part = |i: usize| -> candle_core::Result<Tensor> {
            qkv.narrow(1, i, 1)?
                .squeeze(1)?
                .transpose(0, 1)?
                .contiguous()
        };
        let q = apply(&part(0)?, cos, sin)?;
        let k = apply(&part(1)?, cos, sin)?;
        let v = part(2)?;
        let att = (q.matmul(&k.t()?)? * (hd as f64).powf(-0.5))?;
        let att = candle_nn::ops::softmax_last_dim(&att)?;
        let o = att.matmul(&v)?.transpose(0, 1)?.reshape((n, heads * hd))?;
        let x = (x + b.proj.forward(&o)?)?;
        let m = b.fc2.forward(&act(
            &b.fc1.forward(&layer_norm(&x, &b.norm2)?)?,
            &self.cfg.hidden_act,
        )?)?;
        x + m
    }

    /// One image's patches `(N, C·T·p·p)` with grid `(t, h, w)`.
    pub fn forward(&self, pixels: &Tensor, grid: [usize; 3]) -> candle_core::Result<VisionOut> {
        let dev = pixels.device();
        let merge = self.cfg.spatial_merge_size;
        let coords = patch_coords(grid, merge);
        if coords.len() != pixels.dim(0)? {
            candle_core::bail!("{} patches for grid {grid:?}", pixels.dim(0)?);
        }
        let x = pixels
            .matmul(&self.patch_w.t()?)?
            .broadcast_add(&self.patch_b)?;
        let mut x = (x + self
            .pos_weights(&coords, grid, dev)?
            .matmul(&self.pos_embed)?)?;
        let hd = self.cfg.hidden_size / self.cfg.num_heads;
        let (cos, sin) = vision_cos_sin(&coords, self.theta, hd, dev)?;
        let wide = self.cfg.hidden_size * merge * merge;
        let mut deepstack = Vec::new();
        for (i, b) in self.blocks.iter().enumerate() {
            x = self.block(b, &x, &cos, &sin)?;
            if let Some(j) = self
                .cfg
                .deepstack_visual_indexes
                .iter()
                .position(|&d| d == i)
            {
                // In the order the tower reaches them, as transformers collects them: the k-th
                // reached feeds text layer k.
                deepstack.push(self.deepstack[j].forward(&x, wide)?);
            }
        }
        Ok(VisionOut {
            embeds: self.merger.forward(&x, wide)?,
            deepstack,
        })
    }
}

/// Keeps the activation name checked at load time rather than at the first image.
pub fn check_act(v: &VisionConfig, path: &std::path::Path) -> Result<(), PolicyError> {
    let probe =
        Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).map_err(crate::nn::model_err)?;
    act(&probe, &v.hidden_act)
        .map(|_| ())
        .map_err(|e| crate::config::ckpt_err(path, format!("vision_config.hidden_act: {e}")))
}
