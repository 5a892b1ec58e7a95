//! [`MicroVla`]: the micro VLA checkpoint as a [`Policy`]. One checkpoint answers both
//! instructions (θ_b = θ_s: the slow call reuses the cached image+history prefix); with
//! separate weights, load the base and the reasoner as two policies.

use crate::api::model_err;
use crate::api::{
    BatchPlan, DecodeBatch, DecodeOptions, Mode, PlanOutput, Policy, PolicyError, PolicyInfo,
    Prefilled, StageTimings, TokenCounts,
};
use crate::inputs::{batch_tensors, prepare, Prepared};
use crate::model::net::{MicroVlaNet, ModelConfig, RowKv};
use crate::model::params::Params;
use crate::tokens::codebook::Codebook;
use crate::tokens::tokenizer::{Tokenizer, FAST, SLOW};
use crate::train::checkpoint::write_json;
use crate::vla::consensus::{combine, Consensus};
use crate::vla::decode::{run_rows, Row, RowOut};
use candle_core::{DType, Device, Tensor};
use gvla_core::{Context, Horizons, Waypoint};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.json";
/// The vocabulary in the Hugging Face `tokenizers` format (`tokens/hf.rs`).
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// The vocabulary in this crate's own format (`Tokenizer`); checkpoints saved before the
/// Hugging Face file existed hold it in `tokenizer.json`, and still load.
pub const GVLA_TOKENIZER_FILE: &str = "gvla_tokenizer.json";
/// `config.json`'s Hugging Face keys (ignored on load).
pub const MODEL_TYPE: &str = "gvla_micro_vla";
pub const ARCHITECTURES: [&str; 1] = ["GvlaMicroVla"];

/// Writes a checkpoint's `config.json` (the network shape with Hugging Face's
/// `model_type` and `architectures`), `tokenizer.json` (Hugging Face) and
/// `gvla_tokenizer.json` (ours).
pub(crate) fn write_model_files(
    dir: &Path,
    cfg: &ModelConfig,
    tok: &Tokenizer,
) -> Result<(), PolicyError> {
    let err = |e: serde_json::Error| PolicyError::Checkpoint {
        path: dir.join(CONFIG_FILE).display().to_string(),
        reason: e.to_string(),
    };
    let mut config = serde_json::to_value(cfg).map_err(err)?;
    if let Some(m) = config.as_object_mut() {
        m.insert("model_type".into(), MODEL_TYPE.into());
        m.insert("architectures".into(), serde_json::json!(ARCHITECTURES));
    }
    write_json(&dir.join(CONFIG_FILE), &config)?;
    write_json(
        &dir.join(TOKENIZER_FILE),
        &crate::tokens::hf::to_hf_json(tok),
    )?;
    write_json(&dir.join(GVLA_TOKENIZER_FILE), tok)
}

/// A checkpoint's network shape (its Hugging Face keys dropped) and vocabulary (ours, or
/// the legacy `tokenizer.json` of older checkpoints).
fn read_model_files(dir: &Path) -> Result<(ModelConfig, Tokenizer), PolicyError> {
    let mut config: serde_json::Value = read_json(dir, CONFIG_FILE)?;
    if let Some(m) = config.as_object_mut() {
        m.remove("model_type");
        m.remove("architectures");
    }
    let cfg: ModelConfig = serde_json::from_value(config).map_err(|e| PolicyError::Checkpoint {
        path: dir.join(CONFIG_FILE).display().to_string(),
        reason: e.to_string(),
    })?;
    let tok_file = if dir.join(GVLA_TOKENIZER_FILE).exists() {
        GVLA_TOKENIZER_FILE
    } else {
        TOKENIZER_FILE
    };
    Ok((cfg, read_json(dir, tok_file)?))
}
pub const CODEBOOK_FILE: &str = "codebook.json";
pub const POLICY_FILE: &str = "policy.json";

/// What a checkpoint is, beside the network shape.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct PolicyMeta {
    pub name: String,
    /// "base" or "reasoner".
    pub stage: String,
    pub horizons: Horizons,
    /// Whether the checkpoint was trained on chains of thought (slow mode meaningful).
    pub trained_slow: bool,
    /// How the slow mode decodes: one greedy chain, or several combined (`vla::consensus`).
    pub consensus: Consensus,
}

impl Default for PolicyMeta {
    fn default() -> Self {
        Self {
            name: "micro-vla".into(),
            stage: "base".into(),
            horizons: Horizons::default(),
            trained_slow: false,
            consensus: Consensus::default(),
        }
    }
}

/// Everything needed to run a trained micro VLA.
pub struct MicroVla {
    pub(crate) net: MicroVlaNet,
    pub(crate) cfg: ModelConfig,
    pub(crate) tok: Tokenizer,
    pub(crate) book: Codebook,
    pub(crate) meta: PolicyMeta,
    /// [`Params::digest`] of the weights, seeded with the config: [`Policy::fingerprint`].
    pub(crate) digest: u64,
}

fn read_json<T: serde::de::DeserializeOwned>(dir: &Path, file: &str) -> Result<T, PolicyError> {
    let path = dir.join(file);
    let bytes = std::fs::read(&path).map_err(|e| crate::io::io_err(&path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| PolicyError::Checkpoint {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// A prefilled batch: the cache, the hidden after the instruction `[B, d]`, terminal
/// embeddings and scene embeddings.
pub(crate) type PrefillOut = (Vec<RowKv>, Tensor, Vec<Vec<f32>>, Vec<Vec<f32>>);

/// One batch generation: per-row outputs plus shared wall times.
pub(crate) struct Generation {
    pub rows: Vec<RowOut>,
    pub embeddings: Vec<Vec<f32>>,
    pub scene: Vec<Vec<f32>>,
    pub prefill_ms: f64,
    pub decode_ms: f64,
}

impl MicroVla {
    pub fn from_parts(
        cfg: ModelConfig,
        params: &Params,
        tok: Tokenizer,
        book: Codebook,
        meta: PolicyMeta,
    ) -> Result<Self, PolicyError> {
        let net = MicroVlaNet::new(&cfg, params).map_err(model_err)?;
        let cfg_json = serde_json::to_vec(&cfg).map_err(|e| PolicyError::Model(e.to_string()))?;
        let mut digest = params
            .digest()
            .map_err(model_err)
            .map(|w| gvla_core::fnv1a64(&cfg_json, w))?;
        // The slow mode's decoding is part of what the policy answers; one greedy chain
        // keeps the digests of checkpoints saved before consensus existed.
        if meta.consensus.samples > 1 {
            let c = serde_json::to_vec(&meta.consensus)
                .map_err(|e| PolicyError::Model(e.to_string()))?;
            digest = gvla_core::fnv1a64(&c, digest);
        }
        Ok(Self {
            net,
            cfg,
            tok,
            book,
            meta,
            digest,
        })
    }

    /// Loads `dir/{model.safetensors, config.json, tokenizer.json, codebook.json, policy.json}`.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let (cfg, tok) = read_model_files(dir)?;
        cfg.validate().map_err(|reason| PolicyError::Checkpoint {
            path: dir.join(CONFIG_FILE).display().to_string(),
            reason,
        })?;
        let book: Codebook = read_json(dir, CODEBOOK_FILE)?;
        let meta: PolicyMeta = read_json(dir, POLICY_FILE)?;
        if tok.vocab_size() != cfg.vocab_size || tok.n_codes as usize != book.len() {
            return Err(PolicyError::Checkpoint {
                path: dir.display().to_string(),
                reason: format!(
                    "tokenizer ({} tokens, {} codes), codebook ({} codes) and config ({} tokens) disagree",
                    tok.vocab_size(),
                    tok.n_codes,
                    book.len(),
                    cfg.vocab_size
                ),
            });
        }
        let params = Params::load(&dir.join(WEIGHTS_FILE), &cfg.param_specs(), &Device::Cpu)?;
        Self::from_parts(cfg, &params, tok, book, meta)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tok
    }

    pub fn codebook(&self) -> &Codebook {
        &self.book
    }

    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    pub fn net(&self) -> &MicroVlaNet {
        &self.net
    }

    pub fn prepare(&self, ctx: &Context) -> Prepared {
        prepare(ctx.image(), ctx.history(), &self.cfg)
    }

    pub(crate) fn instr_tensor(b: usize, mode: Mode) -> Result<Tensor, PolicyError> {
        let id = match mode {
            Mode::Fast => FAST,
            Mode::Slow => SLOW,
        };
        Tensor::from_vec(vec![id; b], (b, 1), &Device::Cpu)
            .and_then(|t| t.to_dtype(DType::U32))
            .map_err(model_err)
    }

    /// Position ids `[B, 1]` of the instruction token (`positions`: P in every layout).
    pub(crate) fn instr_position(&self, b: usize) -> Result<Tensor, PolicyError> {
        let p = self.cfg.prefix_len() as u32;
        Tensor::from_vec(vec![p; b], (b, 1), &Device::Cpu).map_err(model_err)
    }

    /// Prefills `items` under `mode` on per-row caches (`MicroVlaNet::prefill_rows`: each
    /// item's values are the ones it gets alone); returns the rows, the hidden after the
    /// instruction, the terminal embeddings and scene embeddings (mean final state of the
    /// image tokens).
    pub(crate) fn prefill_batch(
        &self,
        items: &[&Prepared],
        mode: Mode,
    ) -> Result<PrefillOut, PolicyError> {
        let (patches, history) =
            batch_tensors(items, &self.cfg, &Device::Cpu).map_err(model_err)?;
        let instr = Self::instr_tensor(items.len(), mode)?;
        let pos = self.instr_position(items.len())?;
        let (cache, hidden) = self
            .net
            .prefill_rows(&patches, &history, &instr, &pos)
            .map_err(model_err)?;
        let t = hidden.dim(1).map_err(model_err)?;
        let last = hidden
            .narrow(1, t - 1, 1)
            .and_then(|h| h.squeeze(1))
            .map_err(model_err)?;
        let scene = hidden
            .narrow(1, 0, self.cfg.image_tokens())
            .and_then(|h| h.mean(1))
            .and_then(|h| h.to_vec2::<f32>())
            .map_err(model_err)?;
        let emb = last.to_vec2::<f32>().map_err(model_err)?;
        Ok((cache, last, emb, scene))
    }

    /// Prefill + decode of a batch under one mode, one row per item.
    pub(crate) fn generate(
        &self,
        items: &[&Prepared],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<Generation, PolicyError> {
        self.generate_rows(items, mode, std::slice::from_ref(opts))
    }

    /// [`Self::generate`] with the slow mode's consensus: `k` rows per item, item-major
    /// (`k` = 1 for a fast or a sampling call; `vla::consensus`).
    pub(crate) fn generate_k(
        &self,
        items: &[&Prepared],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<(Generation, usize), PolicyError> {
        let samples = self.meta.consensus.sample_options(mode, opts);
        Ok((self.generate_rows(items, mode, &samples)?, samples.len()))
    }

    /// One prefill per item, then a row per item and sample option, all decoded in one batch
    /// of rows (item-major). The samples share the call's deadline.
    fn generate_rows(
        &self,
        items: &[&Prepared],
        mode: Mode,
        samples: &[DecodeOptions],
    ) -> Result<Generation, PolicyError> {
        let t0 = Instant::now();
        let (cache, last, embeddings, scene) = self.prefill_batch(items, mode)?;
        let prefill_ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Some(d) = samples.first().and_then(|o| o.deadline) {
            if Instant::now() > d {
                return Err(PolicyError::DeadlineExceeded { stage: "prefill" });
            }
        }
        let t1 = Instant::now();
        let instr = match mode {
            Mode::Fast => FAST,
            Mode::Slow => SLOW,
        };
        let states: Vec<Vec<f32>> = last.to_vec2().map_err(model_err)?;
        let mut rows = Vec::with_capacity(items.len() * samples.len());
        for (kv, h) in cache.into_iter().zip(states) {
            for o in samples {
                let row =
                    Row::after_instruction(&self.net, &self.tok, kv.clone(), h.clone(), instr, o);
                rows.push((rows.len(), row));
            }
        }
        let rows = run_rows(&self.net, &self.tok, self.meta.horizons.future_steps, rows)?;
        Ok(Generation {
            rows,
            embeddings,
            scene,
            prefill_ms,
            decode_ms: t1.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// One item's plan from its rows: the row's plan, or the consensus of its samples.
    pub(crate) fn answer(
        &self,
        rows: &[RowOut],
        item: &Prepared,
        mode: Mode,
        embedding: Vec<f32>,
        timings: StageTimings,
    ) -> Result<PlanOutput, PolicyError> {
        match rows {
            [row] => self.to_plan(row, item, mode, embedding, timings),
            _ => {
                let rows = rows.iter().cloned().map(Ok).collect();
                combine(self, rows, item, &embedding, timings)
            }
        }
    }

    /// A row's waypoints through the codebook, `None` where the row failed or holds another
    /// number than the horizon: the one parse rule of plans and rollouts.
    pub(crate) fn row_waypoints(&self, row: &RowOut, item: &Prepared) -> Option<Vec<Waypoint>> {
        let codes = row.error.is_none().then_some(&row.codes)?;
        let w = self.book.decode(&item.raw_history, codes)?;
        (w.len() == self.meta.horizons.future_steps).then_some(w)
    }

    /// Turns one generated row into a plan (or `Unparseable`).
    pub(crate) fn to_plan(
        &self,
        row: &RowOut,
        item: &Prepared,
        mode: Mode,
        embedding: Vec<f32>,
        timings: StageTimings,
    ) -> Result<PlanOutput, PolicyError> {
        let reasoning = match mode {
            Mode::Fast => None,
            Mode::Slow => Some(self.tok.decode_text(&row.thought).unwrap_or_default()),
        };
        if let Some(reason) = &row.error {
            return Err(PolicyError::Unparseable {
                reason: reason.clone(),
                text: reasoning.unwrap_or_default(),
            });
        }
        let waypoints = self
            .row_waypoints(row, item)
            .ok_or_else(|| PolicyError::Unparseable {
                reason: format!("{} waypoint tokens decoded", row.codes.len()),
                text: reasoning.clone().unwrap_or_default(),
            })?;
        Ok(PlanOutput {
            mode,
            waypoints,
            tokens: TokenCounts {
                prompt: self.cfg.prefix_len() + 1,
                reasoning: row.thought.len() + usize::from(mode == Mode::Slow),
                action: row.codes.len(),
            },
            reasoning,
            embedding,
            timings,
        })
    }

    /// Plans many contexts, `batch` at a time. Per-decision timings are the batch's wall
    /// times divided by its size (throughput, not single-call latency).
    pub fn plan_many(
        &self,
        ctxs: &[Context],
        mode: Mode,
        opts: &DecodeOptions,
        batch: usize,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        let mut out = Vec::with_capacity(ctxs.len());
        // Prepared a batch at a time: a whole table's images at once would hold them all.
        for chunk in ctxs.chunks(batch.max(1)) {
            let prepared: Vec<Prepared> = chunk.iter().map(|c| self.prepare(c)).collect();
            out.extend(self.plan_prepared(&prepared, mode, opts)?);
        }
        Ok(out)
    }

    /// Plans prepared items as one batch, each as a caller gets it (a slow decision as the
    /// consensus of its samples): scoring's batches and the training's validation rows.
    pub(crate) fn plan_prepared(
        &self,
        prepared: &[Prepared],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        let refs: Vec<&Prepared> = prepared.iter().collect();
        let (g, k) = self.generate_k(&refs, mode, opts)?;
        let n = prepared.len().max(1) as f64;
        let timings = StageTimings {
            prefill_ms: g.prefill_ms / n,
            decode_ms: g.decode_ms / n,
            total_ms: (g.prefill_ms + g.decode_ms) / n,
        };
        let rows = g
            .rows
            .chunks(k)
            .zip(prepared)
            .zip(g.embeddings)
            .zip(g.scene);
        Ok(rows
            .map(|(((rows, item), emb), scene)| {
                self.answer(rows, item, mode, emb, timings)
                    .map(|plan| BatchPlan {
                        plan,
                        scene_embedding: Some(scene),
                    })
            })
            .collect())
    }
}

impl Policy for MicroVla {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("{}-{}", self.meta.name, self.meta.stage),
            embedding_dim: self.cfg.d_model,
            supports_slow: self.meta.trained_slow,
        }
    }

    fn fingerprint(&self) -> Option<u64> {
        Some(self.digest)
    }

    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError> {
        let item = self.prepare(ctx);
        let (g, _) = self.generate_k(&[&item], mode, opts)?;
        let timings = StageTimings::sequential(g.prefill_ms, g.decode_ms);
        let emb = g
            .embeddings
            .into_iter()
            .next()
            .ok_or(PolicyError::Model("empty generation".into()))?;
        self.answer(&g.rows, &item, mode, emb, timings)
    }

    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError> {
        Ok(Box::new(self.prefill_one(ctx)?))
    }

    fn decode_batch(&self) -> Option<Box<dyn DecodeBatch + '_>> {
        Some(Box::new(crate::vla::batch::MicroBatch::new(self)))
    }

    fn plan_batch(
        &self,
        ctxs: &[Context],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        self.plan_many(ctxs, mode, opts, 32)
    }
}
