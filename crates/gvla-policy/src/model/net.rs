//! The micro VLA network: a pre-LN decoder-only transformer over image patch tokens,
//! history tokens and text/action tokens, with a KV cache for decoding. No linear biases,
//! fused layer norm / softmax with backward (see `ops`), tied input/output embeddings.

use crate::model::ops::{
    attention_residual, fast_gelu, gelu, layer_norm_gain, linear, mlp, softmax_last_dim, Linear,
};
use crate::model::params::Params;
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{Embedding, Module};
use serde::{Deserialize, Serialize};

mod prefill;
mod row_attention;
mod row_kv;
mod row_step;
mod rows;
pub use row_kv::{Lineage, RowKv};

/// Network shape; saved as `config.json` beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub d_model: usize,
    pub n_layers: usize,
    pub n_heads: usize,
    pub mlp_ratio: usize,
    /// The camera image is resized to `image_size`² before patchifying.
    pub image_size: usize,
    pub patch: usize,
    /// Number of history tokens (H_past − 1: the identity u_{t|t} carries nothing).
    pub history_tokens: usize,
    /// Features per history token (see `inputs::history_features`).
    pub history_features: usize,
    pub vocab_size: usize,
    pub max_seq: usize,
    pub ln_eps: f32,
    /// Waypoint position slots shared by both modes (see `positions`); 0 = the legacy
    /// sequential layout of checkpoints saved before this field existed.
    #[serde(default = "legacy_action_positions")]
    pub action_positions: usize,
    /// The MLP's GELU without libm (`ops::fast_gelu`: vectorised, a few ulps from the
    /// exact op, 1.8× the one-thread training step). On for new models; a `config.json`
    /// without it (every checkpoint saved before it existed) means the exact GELU, and it
    /// is left out of `config.json` when off, so those files round-trip unchanged.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fast_gelu: bool,
    /// Attention without a cache (training, whole-sequence scoring) as one fused op per
    /// layer (`ops::attention_residual`: no `T × T` tensors, the softmax's `exp` libm-free),
    /// values equal to the composed ops up to float rounding. On for new models; a
    /// `config.json` without it means the composed ops (as every earlier checkpoint was
    /// trained), and it is left out when off. Decoding with a KV cache always composes.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fused_attention: bool,
}

fn legacy_action_positions() -> usize {
    0
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            d_model: 96,
            n_layers: 3,
            n_heads: 4,
            mlp_ratio: 4,
            image_size: 48,
            patch: 12,
            history_tokens: 8,
            history_features: 6,
            vocab_size: 512,
            max_seq: 192,
            ln_eps: 1e-5,
            action_positions: 24,
            fast_gelu: true,
            fused_attention: true,
        }
    }
}

impl ModelConfig {
    pub fn image_tokens(&self) -> usize {
        let side = self.image_size / self.patch.max(1);
        side * side
    }

    pub fn patch_dim(&self) -> usize {
        self.patch * self.patch * 3
    }

    /// Tokens before the instruction: image patches then history.
    pub fn prefix_len(&self) -> usize {
        self.image_tokens() + self.history_tokens
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.d_model == 0 || self.n_heads == 0 || !self.d_model.is_multiple_of(self.n_heads) {
            return Err(format!(
                "d_model {} must be a positive multiple of n_heads {}",
                self.d_model, self.n_heads
            ));
        }
        if self.patch == 0 || !self.image_size.is_multiple_of(self.patch) || self.image_size == 0 {
            return Err(format!(
                "image_size {} must be a positive multiple of patch {}",
                self.image_size, self.patch
            ));
        }
        if self.n_layers == 0 || self.mlp_ratio == 0 || self.vocab_size == 0 {
            return Err("n_layers, mlp_ratio and vocab_size must be >= 1".into());
        }
        if self.max_seq <= self.prefix_len() + 1 + self.action_positions {
            return Err(format!(
                "max_seq {} leaves no room after the {}-token prompt and {} waypoint slots",
                self.max_seq,
                self.prefix_len() + 1,
                self.action_positions
            ));
        }
        Ok(())
    }

    /// Parameter names and shapes, with the init standard deviation of each
    /// (0 marks a layer-norm gain, initialised to 1).
    pub fn param_specs(&self) -> Vec<(String, Vec<usize>, f32)> {
        let d = self.d_model;
        let std = 0.02f32;
        // GPT-2: residual projections scaled by 1/sqrt(2·layers) so the stream starts small.
        let proj_std = std / (2.0 * self.n_layers as f32).sqrt();
        let mut v = vec![
            ("patch_embed.weight".into(), vec![d, self.patch_dim()], std),
            (
                "history_embed.weight".into(),
                vec![d, self.history_features],
                std,
            ),
            ("tok_embed.weight".into(), vec![self.vocab_size, d], std),
            ("pos_embed".into(), vec![self.max_seq, d], std),
            ("ln_f.weight".into(), vec![d], 0.0),
        ];
        for l in 0..self.n_layers {
            let p = format!("blocks.{l}");
            v.push((format!("{p}.ln1.weight"), vec![d], 0.0));
            v.push((format!("{p}.attn.qkv.weight"), vec![3 * d, d], std));
            v.push((format!("{p}.attn.proj.weight"), vec![d, d], proj_std));
            v.push((format!("{p}.ln2.weight"), vec![d], 0.0));
            v.push((
                format!("{p}.mlp.fc.weight"),
                vec![self.mlp_ratio * d, d],
                std,
            ));
            v.push((
                format!("{p}.mlp.proj.weight"),
                vec![d, self.mlp_ratio * d],
                proj_std,
            ));
        }
        v
    }
}

/// Keys and values of every layer for the sequence so far, `[B, heads, T, d_head]`.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<(Tensor, Tensor)>,
}

impl KvCache {
    pub fn len(&self) -> usize {
        self.layers
            .first()
            .map_or(0, |(k, _)| k.dim(2).unwrap_or(0))
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Drops every position from `len` on (e.g. the fast instruction, so that the slow
    /// instruction can follow the shared image+history prefix).
    pub fn truncate(&mut self, len: usize) -> Result<()> {
        for (k, v) in &mut self.layers {
            *k = k.narrow(2, 0, len)?;
            *v = v.narrow(2, 0, len)?;
        }
        Ok(())
    }
}

struct Block {
    ln1: Tensor,
    qkv: Linear,
    proj: Linear,
    ln2: Tensor,
    fc: Linear,
    fc_proj: Linear,
}

pub struct MicroVlaNet {
    cfg: ModelConfig,
    patch_embed: Linear,
    history_embed: Linear,
    tok_embed: Embedding,
    tok_table: Tensor,
    pos_embed: Tensor,
    ln_f: Tensor,
    blocks: Vec<Block>,
    /// The fewest rows a row step's matmuls run on, measured on first use
    /// (`rows::MicroVlaNet::min_rows`).
    min_rows: std::sync::OnceLock<usize>,
    /// The row step's weights as slices, if its products agree with candle's here
    /// (`row_step.rs`); built on first use.
    row_weights: std::sync::OnceLock<Option<row_step::RowWeights>>,
}

/// Final-layer hidden states (after the last layer norm) and logits for every position.
pub struct ForwardOut {
    pub hidden: Tensor,
    pub logits: Tensor,
}

impl MicroVlaNet {
    pub fn new(cfg: &ModelConfig, p: &Params) -> Result<Self> {
        let lin = |n: &str| p.get(n).map(Linear::new);
        let mut blocks = Vec::with_capacity(cfg.n_layers);
        for l in 0..cfg.n_layers {
            let pre = format!("blocks.{l}");
            blocks.push(Block {
                ln1: p.get(&format!("{pre}.ln1.weight"))?,
                qkv: lin(&format!("{pre}.attn.qkv.weight"))?,
                proj: lin(&format!("{pre}.attn.proj.weight"))?,
                ln2: p.get(&format!("{pre}.ln2.weight"))?,
                fc: lin(&format!("{pre}.mlp.fc.weight"))?,
                fc_proj: lin(&format!("{pre}.mlp.proj.weight"))?,
            });
        }
        let tok_table = p.get("tok_embed.weight")?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_embed: lin("patch_embed.weight")?,
            history_embed: lin("history_embed.weight")?,
            tok_embed: Embedding::new(tok_table.clone(), cfg.d_model),
            tok_table,
            pos_embed: p.get("pos_embed")?,
            ln_f: p.get("ln_f.weight")?,
            blocks,
            min_rows: std::sync::OnceLock::new(),
            row_weights: std::sync::OnceLock::new(),
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn norm(&self, x: &Tensor, gain: &Tensor) -> Result<Tensor> {
        layer_norm_gain(x, gain, self.cfg.ln_eps)
    }

    /// The MLP's activation: the exact GELU, or the libm-free one where configured.
    fn act(&self, x: &Tensor) -> Result<Tensor> {
        if self.cfg.fast_gelu {
            fast_gelu(x)
        } else {
            gelu(x)
        }
    }

    /// Embeds the prompt prefix: `patches [B, P, patch_dim]`, `history [B, Hh, F]`.
    fn embed_prefix(&self, patches: &Tensor, history: &Tensor) -> Result<Tensor> {
        let img = self.patch_embed.forward(patches)?;
        let hist = self.history_embed.forward(history)?;
        Tensor::cat(&[img, hist], 1)
    }

    /// Runs the transformer on `x [B, T, d]` at position ids `pos [B, T]` (u32, see
    /// `positions`), after the `cache.len()` tokens already cached; appends to `cache`.
    fn run(&self, x: &Tensor, pos: &Tensor, mut cache: Option<&mut KvCache>) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let offset = cache.as_deref().map_or(0, KvCache::len);
        let max_pos = pos.flatten_all()?.max(0)?.to_scalar::<u32>()? as usize;
        if max_pos >= self.cfg.max_seq {
            candle_core::bail!("position {} exceeds max_seq {}", max_pos, self.cfg.max_seq);
        }
        let pe = self
            .pos_embed
            .index_select(&pos.flatten_all()?, 0)?
            .reshape((b, t, d))?;
        let h = (x + pe)?;
        if cache.is_none() && self.cfg.fused_attention {
            // The training forward: activations as `[B·T, d]` rows from here on, so no
            // block adds reshape nodes to the graph (`ops::attention_residual`).
            let h = self.blocks_on_rows(h.reshape((b * t, d))?, t)?;
            return h.reshape((b, t, d));
        }
        let mask = if t > 1 {
            Some(causal_mask(t, offset, x.device())?)
        } else {
            None
        };
        let mut h = h;
        for (li, blk) in self.blocks.iter().enumerate() {
            let a_in = self.norm(&h, &blk.ln1)?;
            let qkv = blk.qkv.forward(&a_in)?;
            let y = self.composed_attention(&qkv, li, cache.as_deref_mut(), mask.as_ref())?;
            h = (h + blk.proj.forward(&y)?)?;
            h = self.mlp_residual(&h, blk, false)?;
        }
        self.norm(&h, &self.ln_f)
    }

    /// The blocks and the final norm on rows `h [B·T, d]` of sequences of `t` tokens, with
    /// the fused attention and MLP and no cache.
    fn blocks_on_rows(&self, mut h: Tensor, t: usize) -> Result<Tensor> {
        for blk in &self.blocks {
            let (wqkv, wo) = (blk.qkv.weight(), blk.proj.weight());
            let (heads, eps) = (self.cfg.n_heads, self.cfg.ln_eps);
            h = attention_residual(&h, &blk.ln1, wqkv, wo, t, heads, eps)?;
            h = self.mlp_residual(&h, blk, true)?;
        }
        self.norm(&h, &self.ln_f)
    }

    /// `h + MLP(norm(h))`, the second half of a block: on rows `[B·T, d]` as one op where
    /// `fused` (`ops::mlp`, the composed ops' bits without their gradient buffers), from the
    /// composed ops otherwise.
    fn mlp_residual(&self, h: &Tensor, blk: &Block, fused: bool) -> Result<Tensor> {
        let m_in = self.norm(h, &blk.ln2)?;
        let m = if fused {
            mlp(
                &m_in,
                blk.fc.weight(),
                blk.fc_proj.weight(),
                self.cfg.fast_gelu,
            )?
        } else {
            blk.fc_proj.forward(&self.act(&blk.fc.forward(&m_in)?)?)?
        };
        h + m
    }

    /// Attention of layer `li` from candle ops on `qkv [B, T, 3d]`, through `cache` when
    /// decoding (its keys and values appended), under the additive `mask`.
    fn composed_attention(
        &self,
        qkv: &Tensor,
        li: usize,
        cache: Option<&mut KvCache>,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (q, mut k, mut v) = split_heads(qkv, self.cfg.n_heads)?;
        if let Some(c) = cache {
            if let Some((pk, pv)) = c.layers.get(li) {
                k = Tensor::cat(&[pk, &k], 2)?;
                v = Tensor::cat(&[pv, &v], 2)?;
                c.layers[li] = (k.clone(), v.clone());
            } else {
                c.layers.push((k.clone(), v.clone()));
            }
        }
        attend(&q, &k, &v, mask)
    }

    fn head(&self, hidden: &Tensor) -> Result<Tensor> {
        linear(hidden, &self.tok_table)
    }

    /// Embeds prefix + `tokens [B, T]` into `[B, P + T, d]` (positions are added in `run`).
    fn embed_sequence(
        &self,
        patches: &Tensor,
        history: &Tensor,
        tokens: &Tensor,
    ) -> Result<Tensor> {
        let prefix = self.embed_prefix(patches, history)?;
        let toks = self.tok_embed.forward(tokens)?;
        Tensor::cat(&[prefix, toks], 1)
    }

    /// Position ids `[B, P + T]`: the prefix at 0..P, then `tok_pos [B, T]`.
    fn full_positions(&self, tok_pos: &Tensor) -> Result<Tensor> {
        let b = tok_pos.dim(0)?;
        let p = self.cfg.prefix_len() as u32;
        let prefix = Tensor::arange(0u32, p, tok_pos.device())?
            .unsqueeze(0)?
            .broadcast_as((b, p as usize))?;
        Tensor::cat(&[&prefix, tok_pos], 1)
    }

    /// Full forward over prefix + `tokens [B, T]` at `tok_pos [B, T]`, without a cache.
    pub fn forward(
        &self,
        patches: &Tensor,
        history: &Tensor,
        tokens: &Tensor,
        tok_pos: &Tensor,
    ) -> Result<ForwardOut> {
        let hidden = self.hidden(patches, history, tokens, tok_pos)?;
        let logits = self.head(&hidden)?;
        Ok(ForwardOut { hidden, logits })
    }

    /// Final hidden states `[B, prefix + T, d]` of a full forward.
    pub fn hidden(
        &self,
        patches: &Tensor,
        history: &Tensor,
        tokens: &Tensor,
        tok_pos: &Tensor,
    ) -> Result<Tensor> {
        let x = self.embed_sequence(patches, history, tokens)?;
        self.run(&x, &self.full_positions(tok_pos)?, None)
    }

    /// Training logits `[B·T, V]` at the token positions only (the prefix predicts nothing).
    pub fn token_logits(
        &self,
        patches: &Tensor,
        history: &Tensor,
        tokens: &Tensor,
        tok_pos: &Tensor,
    ) -> Result<Tensor> {
        let t = tokens.dim(1)?;
        let h = self.hidden(patches, history, tokens, tok_pos)?;
        let (b, total, d) = h.dims3()?;
        let h = h.narrow(1, total - t, t)?.reshape((b * t, d))?;
        h.matmul(&self.tok_table.t()?)
    }

    /// Prefill of prefix + `tokens` (at `tok_pos`) into a fresh cache; returns all final
    /// hidden states `[B, T, d]` (logits are computed by the caller where it needs them).
    pub fn prefill(
        &self,
        patches: &Tensor,
        history: &Tensor,
        tokens: &Tensor,
        tok_pos: &Tensor,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        *cache = KvCache::default();
        let x = self.embed_sequence(patches, history, tokens)?;
        self.run(&x, &self.full_positions(tok_pos)?, Some(cache))
    }

    /// Appends input *embeddings* `x [B, T, d]` (not token ids) at `pos [B, T]` to the
    /// cache in one forward; returns their final hidden states `[B, T, d]`. The latent tier
    /// (`latent`) feeds hidden states back as inputs and reads its query tokens through it.
    pub fn extend(&self, x: &Tensor, pos: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        self.run(x, pos, Some(cache))
    }

    /// Input embedding rows `[N, d]` of `tokens [N]` (u32).
    pub fn embed_tokens(&self, tokens: &Tensor) -> Result<Tensor> {
        self.tok_embed.forward(tokens)
    }

    /// Logits `[B, V]` for hidden states `[B, d]`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        hidden.matmul(&self.tok_table.t()?)
    }
}

/// q, k and v `[B, heads, T, dh]` out of the packed projection `qkv [B, T, 3d]`.
pub(crate) fn split_heads(qkv: &Tensor, heads: usize) -> Result<(Tensor, Tensor, Tensor)> {
    let (b, t, three_d) = qkv.dims3()?;
    let qkv = qkv.reshape((b, t, 3, heads, three_d / 3 / heads))?;
    let part = |i| {
        qkv.narrow(2, i, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()
    };
    Ok((part(0)?, part(1)?, part(2)?))
}

/// softmax(q kᵀ / √dh + mask) v from candle ops, the heads merged back: `[B, Tq, d]`.
pub(crate) fn attend(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let (b, nh, t, dh) = q.dims4()?;
    let mut att = (q.matmul(&k.t()?)? * (1.0 / (dh as f64).sqrt()))?;
    if let Some(m) = mask {
        att = att.broadcast_add(m)?;
    }
    let att = softmax_last_dim(&att)?;
    att.matmul(v)?.transpose(1, 2)?.reshape((b, t, nh * dh))
}

/// Additive causal mask `[T, offset+T]`: query i sees keys 0..=offset+i.
pub fn causal_mask(t: usize, offset: usize, dev: &Device) -> Result<Tensor> {
    let total = offset + t;
    let m: Vec<f32> = (0..t)
        .flat_map(|i| {
            (0..total).map(move |j| {
                if j <= offset + i {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
        })
        .collect();
    Tensor::from_vec(m, (t, total), dev)?.to_dtype(DType::F32)
}

/// Row-wise negative log-likelihood `[N]` of `targets [N]` (u32) under log-softmax `logits [N, V]`.
pub fn token_nll(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let max = logits.max_keepdim(D::Minus1)?.detach();
    let shifted = logits.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    let picked = shifted.gather(&targets.unsqueeze(1)?, 1)?;
    (lse - picked)?.squeeze(1)
}

/// Σ nll · weight over the rows of `logits [N, V]`, `targets [N]` (u32), `weights [N]` (0
/// masks a row). The training loss is this divided by the whole batch's weight total
/// (`train::shards`: each shard of a batch divides by the same total).
pub fn weighted_nll_sum(logits: &Tensor, targets: &Tensor, weights: &Tensor) -> Result<Tensor> {
    (token_nll(logits, targets)? * weights)?.sum_all()
}
