//! The verbalizer V_ψ: a small decoder that **cross-attends** to the student's M latents
//! and writes a chain of thought in the teacher's vocabulary (`SLOW` starts it, `ACT` ends
//! it). Trained with language modelling on τ⁺ (the warm-up phase of the supplement's
//! §B.2); then, frozen, it scores L_verb's preference term (τ⁺ over τ⁻,
//! [`Verbalizer::preference_loss`]) whose gradient trains the student's latents. It is off
//! the action path: a latent decision never waits for it; people read its text
//! (`LatentVla::explain`).
//!
//! Each layer: causal self-attention over the words so far, cross-attention from them to
//! the projected latents, GELU MLP (pre-LN, no biases, the backbone's fused ops).

use crate::model::net::{causal_mask, token_nll};
use crate::model::ops::{gelu, layer_norm_gain, linear, softmax_last_dim, Linear};
use crate::model::params::Params;
use crate::tokens::tokenizer::{Tokenizer, ACT, PAD, SLOW};
use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

/// File of V_ψ's weights in a student directory (its shape is in `latent.json`).
pub const VERBALIZER_FILE: &str = "verbalizer.safetensors";

/// Shape of V_ψ; saved inside `latent.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerbalizerConfig {
    pub d_model: usize,
    pub n_layers: usize,
    pub n_heads: usize,
    /// Cap on written tokens; a text without `ACT` by then does not parse.
    pub max_tokens: usize,
}

impl Default for VerbalizerConfig {
    fn default() -> Self {
        Self {
            d_model: 64,
            n_layers: 2,
            n_heads: 4,
            max_tokens: 96,
        }
    }
}

impl VerbalizerConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.d_model == 0 || self.n_heads == 0 || !self.d_model.is_multiple_of(self.n_heads) {
            return Err("verbalizer d_model must be a positive multiple of n_heads".into());
        }
        if self.n_layers == 0 || self.max_tokens == 0 {
            return Err("verbalizer n_layers and max_tokens must be >= 1".into());
        }
        Ok(())
    }

    /// Parameters (`verb.*`) for latents of width `d_latent`, `m` of them, over `vocab` tokens.
    pub fn param_specs(
        &self,
        d_latent: usize,
        m: usize,
        vocab: usize,
    ) -> Vec<(String, Vec<usize>, f32)> {
        let d = self.d_model;
        let std = 0.02f32;
        let proj_std = std / (2.0 * self.n_layers as f32).sqrt();
        let mut v = vec![
            ("verb.tok".into(), vec![vocab, d], std),
            ("verb.pos".into(), vec![self.max_tokens + 1, d], std),
            ("verb.mem_proj".into(), vec![d, d_latent], std),
            ("verb.mem_pos".into(), vec![m, d], std),
            ("verb.ln_f".into(), vec![d], 0.0),
        ];
        for l in 0..self.n_layers {
            let p = format!("verb.blocks.{l}");
            for (n, shape, s) in [
                ("ln1", vec![d], 0.0),
                ("qkv", vec![3 * d, d], std),
                ("proj", vec![d, d], proj_std),
                ("ln2", vec![d], 0.0),
                ("q", vec![d, d], std),
                ("kv", vec![2 * d, d], std),
                ("cproj", vec![d, d], proj_std),
                ("ln3", vec![d], 0.0),
                ("fc", vec![4 * d, d], std),
                ("fc_proj", vec![d, 4 * d], proj_std),
            ] {
                v.push((format!("{p}.{n}"), shape, s));
            }
        }
        v
    }
}

struct Block {
    ln1: Tensor,
    qkv: Linear,
    proj: Linear,
    ln2: Tensor,
    q: Linear,
    kv: Linear,
    cproj: Linear,
    ln3: Tensor,
    fc: Linear,
    fc_proj: Linear,
}

/// V_ψ with its weights.
pub(crate) struct Verbalizer {
    cfg: VerbalizerConfig,
    tok: Tensor,
    pos: Tensor,
    mem_proj: Tensor,
    mem_pos: Tensor,
    ln_f: Tensor,
    blocks: Vec<Block>,
}

/// Multi-head attention of `q [B, T, d]` over `k, v [B, S, d]`, with an additive mask.
fn attend(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, t, d) = q.dims3()?;
    let s = k.dim(1)?;
    let dh = d / heads;
    let split = |x: &Tensor, n: usize| x.reshape((b, n, heads, dh))?.transpose(1, 2)?.contiguous();
    let (q, k, v) = (split(q, t)?, split(k, s)?, split(v, s)?);
    let mut att = (q.matmul(&k.t()?)? * (1.0 / (dh as f64).sqrt()))?;
    if let Some(m) = mask {
        att = att.broadcast_add(m)?;
    }
    softmax_last_dim(&att)?
        .matmul(&v)?
        .transpose(1, 2)?
        .reshape((b, t, d))
}

impl Verbalizer {
    pub fn new(cfg: &VerbalizerConfig, p: &Params) -> Result<Self> {
        let lin = |n: &str| p.get(n).map(Linear::new);
        let mut blocks = Vec::with_capacity(cfg.n_layers);
        for l in 0..cfg.n_layers {
            let n = |x: &str| format!("verb.blocks.{l}.{x}");
            blocks.push(Block {
                ln1: p.get(&n("ln1"))?,
                qkv: lin(&n("qkv"))?,
                proj: lin(&n("proj"))?,
                ln2: p.get(&n("ln2"))?,
                q: lin(&n("q"))?,
                kv: lin(&n("kv"))?,
                cproj: lin(&n("cproj"))?,
                ln3: p.get(&n("ln3"))?,
                fc: lin(&n("fc"))?,
                fc_proj: lin(&n("fc_proj"))?,
            });
        }
        Ok(Self {
            cfg: cfg.clone(),
            tok: p.get("verb.tok")?,
            pos: p.get("verb.pos")?,
            mem_proj: p.get("verb.mem_proj")?,
            mem_pos: p.get("verb.mem_pos")?,
            ln_f: p.get("verb.ln_f")?,
            blocks,
        })
    }

    fn norm(x: &Tensor, g: &Tensor) -> Result<Tensor> {
        layer_norm_gain(x, g, 1e-5)
    }

    /// Final states `[B, T, d]` of `tokens [B, T]` (u32) written about latents `z [B, M, d_z]`.
    fn hidden(&self, z: &Tensor, tokens: &Tensor) -> Result<Tensor> {
        let (b, t) = tokens.dims2()?;
        let (d, nh) = (self.cfg.d_model, self.cfg.n_heads);
        let mem = linear(z, &self.mem_proj)?.broadcast_add(&self.mem_pos)?;
        let mut x = self
            .tok
            .index_select(&tokens.flatten_all()?, 0)?
            .reshape((b, t, d))?
            .broadcast_add(&self.pos.narrow(0, 0, t)?)?;
        let mask = causal_mask(t, 0, &Device::Cpu)?;
        for blk in &self.blocks {
            let a = Self::norm(&x, &blk.ln1)?;
            let qkv = blk.qkv.forward(&a)?;
            let (q, k, v) = (
                qkv.narrow(2, 0, d)?,
                qkv.narrow(2, d, d)?,
                qkv.narrow(2, 2 * d, d)?,
            );
            x = (&x + blk.proj.forward(&attend(&q, &k, &v, nh, Some(&mask))?)?)?;
            let c = Self::norm(&x, &blk.ln2)?;
            let kv = blk.kv.forward(&mem)?;
            let (k, v) = (kv.narrow(2, 0, d)?, kv.narrow(2, d, d)?);
            x = (&x
                + blk
                    .cproj
                    .forward(&attend(&blk.q.forward(&c)?, &k, &v, nh, None)?)?)?;
            let m = Self::norm(&x, &blk.ln3)?;
            x = (&x + blk.fc_proj.forward(&gelu(&blk.fc.forward(&m)?)?)?)?;
        }
        Self::norm(&x, &self.ln_f)
    }

    /// Language-modelling loss of V_ψ on each row's chain of thought (word tokens) given its
    /// latents `z [B, M, d_z]`: inputs `SLOW w_1 … w_n`, targets `w_1 … w_n ACT`.
    pub fn lm_loss(&self, z: &Tensor, texts: &[Vec<u32>]) -> Result<Tensor> {
        let (nll, w) = self.token_nll(z, texts)?;
        (nll * &w)?.sum_all()?.broadcast_div(&w.sum_all()?)
    }

    /// Mean per-token log-likelihood `[B]` of each row's text given its latents (the
    /// length-normalised log V_ψ(τ | z) of the preference term).
    pub fn text_logprob(&self, z: &Tensor, texts: &[Vec<u32>]) -> Result<Tensor> {
        let (nll, w) = self.token_nll(z, texts)?;
        let n = w.sum(1)?;
        (nll * &w)?.sum(1)?.neg()?.broadcast_div(&n)
    }

    /// L_verb's preference term (Eq. 4, V_ψ frozen by the caller): −log σ(β·(log V_ψ(τ⁺|z)
    /// − log V_ψ(τ⁻|z))), length-normalised log-likelihoods, mean over the rows; its
    /// gradient moves the latents `z` toward what explains the better rollout.
    pub fn preference_loss(
        &self,
        z: &Tensor,
        pos: &[Vec<u32>],
        neg: &[Vec<u32>],
        beta: f64,
    ) -> Result<Tensor> {
        let margin = ((self.text_logprob(z, pos)? - self.text_logprob(z, neg)?)? * beta)?;
        // −log σ(x) = softplus(−x) = relu(−x) + log(1 + e^{−|x|}), stable for any x.
        let x = margin.neg()?;
        let soft = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        soft.mean_all()
    }

    /// Per-token NLL `[B, T]` of each row's text (targets `w_1 … w_n ACT`) and its mask.
    fn token_nll(&self, z: &Tensor, texts: &[Vec<u32>]) -> Result<(Tensor, Tensor)> {
        let cap = self.cfg.max_tokens;
        let len = texts
            .iter()
            .map(|t| t.len().min(cap) + 1)
            .max()
            .unwrap_or(1);
        let (mut inp, mut tgt, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for t in texts {
            let t = &t[..t.len().min(cap)];
            let pad = len - t.len() - 1;
            inp.extend(
                std::iter::once(SLOW)
                    .chain(t.iter().copied())
                    .chain(std::iter::repeat_n(PAD, pad)),
            );
            tgt.extend(
                t.iter()
                    .copied()
                    .chain([ACT])
                    .chain(std::iter::repeat_n(PAD, pad)),
            );
            w.extend(std::iter::repeat_n(1f32, t.len() + 1).chain(std::iter::repeat_n(0.0, pad)));
        }
        let b = texts.len();
        let inp = Tensor::from_vec(inp, (b, len), &Device::Cpu)?;
        let h = self.hidden(z, &inp)?.reshape((b * len, self.cfg.d_model))?;
        let logits = h.matmul(&self.tok.t()?)?;
        let tgt = Tensor::from_vec(tgt, b * len, &Device::Cpu)?;
        let w = Tensor::from_vec(w, (b, len), &Device::Cpu)?;
        Ok((token_nll(&logits, &tgt)?.reshape((b, len))?, w))
    }

    /// Greedy text for each row of `z [B, M, d_z]`: words until `ACT`. `Err(text so far)`
    /// where a row writes `max_tokens` words without `ACT` (the caller reports it as
    /// unparseable). Recomputes the prefix each step (no cache: it is off the action path).
    pub fn write(
        &self,
        z: &Tensor,
        tok: &Tokenizer,
    ) -> Result<Vec<std::result::Result<String, String>>> {
        let b = z.dim(0)?;
        let words = tok.word_range();
        let mut rows: Vec<Vec<u32>> = vec![vec![SLOW]; b];
        let mut done = vec![false; b];
        for _ in 0..self.cfg.max_tokens {
            let t = rows[0].len();
            let flat: Vec<u32> = rows.iter().flatten().copied().collect();
            let h = self.hidden(z, &Tensor::from_vec(flat, (b, t), &Device::Cpu)?)?;
            let logits = h.narrow(1, t - 1, 1)?.squeeze(1)?.matmul(&self.tok.t()?)?;
            let logits: Vec<Vec<f32>> = logits.to_vec2()?;
            for (i, l) in logits.iter().enumerate() {
                let next = if done[i] {
                    PAD
                } else {
                    best_of(l, words.clone().chain([ACT]))
                };
                done[i] |= next == ACT;
                rows[i].push(next);
            }
            if done.iter().all(|d| *d) {
                break;
            }
        }
        Ok(rows
            .iter()
            .zip(done)
            .map(|(r, ended)| {
                let w: Vec<u32> = r[1..]
                    .iter()
                    .copied()
                    .take_while(|&x| x != ACT && x != PAD)
                    .collect();
                let text = tok.decode_text(&w).unwrap_or_default();
                if ended {
                    Ok(text)
                } else {
                    Err(text)
                }
            })
            .collect())
    }
}

/// The candidate with the largest logit.
fn best_of(logits: &[f32], cands: impl Iterator<Item = u32>) -> u32 {
    let mut best = (f32::NEG_INFINITY, ACT);
    for c in cands {
        if let Some(&v) = logits.get(c as usize) {
            if v > best.0 {
                best = (v, c);
            }
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// A random V_ψ over 12 tokens and latents z [2, 3, 8] as a variable.
    fn tiny() -> (Verbalizer, Var) {
        let cfg = VerbalizerConfig {
            d_model: 16,
            n_layers: 1,
            n_heads: 2,
            max_tokens: 8,
        };
        let p = Params::init(&cfg.param_specs(8, 3, 12), 7, &Device::Cpu).unwrap();
        let v = Verbalizer::new(&cfg, &p).unwrap();
        let z =
            Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 8), &Device::Cpu).unwrap()).unwrap();
        (v, z)
    }

    /// The preference term's gradient reaches the latents and matches finite differences
    /// (V_ψ frozen: only z moves).
    #[test]
    fn preference_gradient_matches_finite_differences() {
        let (v, z) = tiny();
        let pos = vec![vec![5, 6, 7], vec![8, 9]];
        let neg = vec![vec![10, 11], vec![6, 6, 5, 11]];
        let loss = |z: &Tensor| {
            v.preference_loss(z, &pos, &neg, 2.0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let l0 = v.preference_loss(z.as_tensor(), &pos, &neg, 2.0).unwrap();
        let g = l0.backward().unwrap();
        let gz = g.get(z.as_tensor()).unwrap();
        let gv: Vec<f32> = gz.flatten_all().unwrap().to_vec1().unwrap();
        assert!(gv.iter().any(|x| x.abs() > 1e-6), "no gradient reaches z");
        let flat: Vec<f32> = z.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let at = |k: usize, e: f32| {
            let mut f = flat.clone();
            f[k] += e;
            Tensor::from_vec(f, (2, 3, 8), &Device::Cpu).unwrap()
        };
        let eps = 1e-2f32;
        for k in [0usize, 13, 29, 47] {
            let fd = (loss(&at(k, eps)) - loss(&at(k, -eps))) / (2.0 * eps as f64);
            let an = gv[k] as f64;
            assert!(
                (fd - an).abs() <= 1e-3 + 0.05 * an.abs().max(fd.abs()),
                "coordinate {k}: finite difference {fd}, backward {an}"
            );
        }
        // Equal texts: margin 0, loss log 2, whatever the latents.
        let same = v.preference_loss(z.as_tensor(), &pos, &pos, 2.0).unwrap();
        let same = same.to_scalar::<f32>().unwrap() as f64;
        assert!((same - std::f64::consts::LN_2).abs() < 1e-5, "{same}");
    }
}
