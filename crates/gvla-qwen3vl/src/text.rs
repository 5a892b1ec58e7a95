//! The Qwen3-VL text decoder: pre-norm layers with grouped-query attention, per-head q/k RMS
//! norm, interleaved M-RoPE, SwiGLU MLP; deepstack features added to the image positions after
//! the first layers; final RMS norm; `lm_head` or the tied token embedding.

use crate::config::{Qwen3VlConfig, TextConfig, TextRope};
use crate::nn::{act, rms_norm};
use crate::rope::{apply, text_cos_sin};
use crate::weights::Weights;
use candle_core::Tensor;
use candle_nn::{Linear, Module};
use gvla_policy::PolicyError;

struct Layer {
    input_norm: Tensor,
    post_norm: Tensor,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    q_norm: Tensor,
    k_norm: Tensor,
    gate: Linear,
    up: Linear,
    down: Linear,
}

pub struct Text {
    pub cfg: TextConfig,
    pub rope: TextRope,
    embed: Tensor,
    layers: Vec<Layer>,
    norm: Tensor,
    lm_head: Tensor,
}

/// Keys and values of every layer, `(1, kv_heads, positions, head_dim)`; empty before a prefill.
#[derive(Clone, Default)]
pub struct Cache {
    kv: Vec<(Tensor, Tensor)>,
}

impl Cache {
    pub fn len(&self) -> usize {
        self.kv
            .first()
            .and_then(|(k, _)| k.dim(2).ok())
            .unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Keeps the first `n` positions (a shared prefix reused by another prompt).
    pub fn truncate(&mut self, n: usize) -> candle_core::Result<()> {
        for (k, v) in &mut self.kv {
            *k = k.narrow(2, 0, n)?;
            *v = v.narrow(2, 0, n)?;
        }
        Ok(())
    }
}

/// Visual rows to add after text layer `k` (deepstack), at the image positions.
pub struct Deepstack<'a> {
    pub positions: &'a [usize],
    pub features: &'a [Tensor],
}

impl Text {
    pub fn load(
        w: &Weights,
        cfg: &Qwen3VlConfig,
        path: &std::path::Path,
    ) -> Result<Self, PolicyError> {
        let t = cfg.text_config.clone();
        let (h, hd) = (t.hidden_size, t.head_dim);
        let (qd, kd) = (t.num_attention_heads * hd, t.num_key_value_heads * hd);
        let p = "model.language_model";
        let mut layers = Vec::with_capacity(t.num_hidden_layers);
        for i in 0..t.num_hidden_layers {
            let l = format!("{p}.layers.{i}");
            let b = t.attention_bias;
            layers.push(Layer {
                input_norm: w.get(&format!("{l}.input_layernorm.weight"), &[h])?,
                post_norm: w.get(&format!("{l}.post_attention_layernorm.weight"), &[h])?,
                q: w.linear(&format!("{l}.self_attn.q_proj"), h, qd, b)?,
                k: w.linear(&format!("{l}.self_attn.k_proj"), h, kd, b)?,
                v: w.linear(&format!("{l}.self_attn.v_proj"), h, kd, b)?,
                o: w.linear(&format!("{l}.self_attn.o_proj"), qd, h, b)?,
                q_norm: w.get(&format!("{l}.self_attn.q_norm.weight"), &[hd])?,
                k_norm: w.get(&format!("{l}.self_attn.k_norm.weight"), &[hd])?,
                gate: w.linear(&format!("{l}.mlp.gate_proj"), h, t.intermediate_size, false)?,
                up: w.linear(&format!("{l}.mlp.up_proj"), h, t.intermediate_size, false)?,
                down: w.linear(&format!("{l}.mlp.down_proj"), t.intermediate_size, h, false)?,
            });
        }
        let embed = w.get(&format!("{p}.embed_tokens.weight"), &[t.vocab_size, h])?;
        let lm_head = if w.contains("lm_head.weight") {
            w.get("lm_head.weight", &[t.vocab_size, h])?
        } else if cfg.tied_embeddings() {
            embed.clone()
        } else {
            return Err(crate::config::ckpt_err(
                path,
                "no lm_head.weight in the weights and tie_word_embeddings is not true",
            ));
        };
        Ok(Self {
            rope: cfg.text_rope(path)?,
            norm: w.get(&format!("{p}.norm.weight"), &[h])?,
            embed,
            layers,
            lm_head,
            cfg: t,
        })
    }

    /// Token embeddings `(T, hidden)`.
    pub fn embed(&self, ids: &[u32]) -> candle_core::Result<Tensor> {
        let idx = Tensor::new(ids, self.embed.device())?;
        self.embed.index_select(&idx, 0)
    }

    fn attention(
        &self,
        l: &Layer,
        x: &Tensor,
        cs: &(Tensor, Tensor),
        past: Option<&(Tensor, Tensor)>,
    ) -> candle_core::Result<(Tensor, (Tensor, Tensor))> {
        let t = x.dim(0)?;
        let hd = self.cfg.head_dim;
        let (nh, nkv) = (self.cfg.num_attention_heads, self.cfg.num_key_value_heads);
        let eps = self.cfg.rms_norm_eps;
        let heads =
            |lin: &Linear, n: usize, norm: Option<&Tensor>| -> candle_core::Result<Tensor> {
                let y = lin.forward(x)?.reshape((t, n, hd))?;
                let y = match norm {
                    Some(w) => rms_norm(&y, w, eps)?,
                    None => y,
                };
                y.transpose(0, 1)?.unsqueeze(0)?.contiguous()
            };
        let q = apply(&heads(&l.q, nh, Some(&l.q_norm))?, &cs.0, &cs.1)?;
        let k = apply(&heads(&l.k, nkv, Some(&l.k_norm))?, &cs.0, &cs.1)?;
        let v = heads(&l.v, nkv, None)?;
        let (k, v) = match past {
            Some((pk, pv)) => (Tensor::cat(&[pk, &k], 2)?, Tensor::cat(&[pv, &v], 2)?),
            None => (k, v),
        };
        let total = k.dim(2)?;
        let rep = nh / nkv;
        let expand = |y: &Tensor| -> candle_core::Result<Tensor> {
            y.unsqueeze(2)?
                .expand((1, nkv, rep, total, hd))?
                .reshape((1, nh, total, hd))
        };
        let mut att = (q.matmul(&expand(&k)?.t()?)? * (hd as f64).powf(-0.5))?;
        if t > 1 {
            att = att.broadcast_add(&gvla_policy::causal_mask(t, total - t, x.device())?)?;
        }
        let att = candle_nn::ops::softmax_last_dim(&att)?;
        let o = att
            .matmul(&expand(&v)?)?
            .squeeze(0)?
            .transpose(0, 1)?
            .reshape((t, nh * hd))?;
        Ok((l.o.forward(&o)?, (k, v)))
    }

    /// Runs `x` (`(T, hidden)` input embeddings at position ids `[3][T]`) through the decoder,
    /// extending `cache`; returns the final-norm hidden states `(T, hidden)`.
    pub fn forward(
        &self,
        x: Tensor,
        ids: &[Vec<i64>; 3],
        cache: &mut Cache,
        deepstack: Option<&Deepstack>,
    ) -> candle_core::Result<Tensor> {
        let cs = text_cos_sin(ids, &self.rope, self.cfg.head_dim, x.device())?;
        let mut h = x;
        let mut kv = Vec::with_capacity(self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            let eps = self.cfg.rms_norm_eps;
            let (a, new_kv) =
                self.attention(l, &rms_norm(&h, &l.input_norm, eps)?, &cs, cache.kv.get(i))?;
            kv.push(new_kv);
            h = (h + a)?;
            let n = rms_norm(&h, &l.post_norm, eps)?;
            let m = l.down.forward(
                &(act(&l.gate.forward(&n)?, &self.cfg.hidden_act)? * l.up.forward(&n)?)?,
            )?;
            h = (h + m)?;
            if let Some(ds) = deepstack.and_then(|d| d.features.get(i).map(|f| (d.positions, f))) {
                h = add_rows(&h, ds.0, ds.1)?;
            }
        }
        cache.kv = kv;
        rms_norm(&h, &self.norm, self.cfg.rms_norm_eps)
    }

    /// Logits `(T, vocab)` of final hidden states.
    pub fn logits(&self, hidden: &Tensor) -> candle_core::Result<Tensor> {
        hidden.matmul(&self.lm_head.t()?)
    }
}

/// `h` with `rows` added at `positions` (one row of `rows` per position, in order).
fn add_rows(h: &Tensor, positions: &[usize], rows: &Tensor) -> candle_core::Result<Tensor> {
    let (t, d) = h.dims2()?;
    if rows.dims2()? != (positions.len(), d) {
        candle_core::bail!(
            "deepstack rows {:?} for {} image positions",
            rows.dims(),
            positions.len()
        );
    }
    let idx: Vec<u32> = positions.iter().map(|&p| p as u32).collect();
    if positions.iter().any(|&p| p >= t) {
        candle_core::bail!("deepstack position beyond {t} tokens");
    }
    h.index_add(&Tensor::new(idx.as_slice(), h.device())?, rows, 0)
}
