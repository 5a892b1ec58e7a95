//! The `Policy` interface: product, not a detail of the micro VLA. Real checkpoints and
//! remote engines (`gvla-remote`) implement the same traits.

use gvla_core::{Context, Waypoint};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Which instruction conditions generation: l_b (fast, waypoints directly) or
/// l_s (slow, chain of thought first, then waypoints).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Fast,
    Slow,
}

/// Decoding settings. Greedy unless `temperature > 0`, in which case sampling uses `seed`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecodeOptions {
    pub temperature: f64,
    pub seed: u64,
    /// Cap on chain-of-thought tokens in slow mode.
    pub max_reasoning_tokens: usize,
    /// Sample only the chain of thought at `temperature` and pick the plan's tokens greedily,
    /// so that a rollout's plan is the policy's answer to its sampled chain (self-training
    /// ranks chains by that plan's ADE, `train::self_train`). The micro VLA's decoder reads it;
    /// a remote engine samples as it is told by `temperature`.
    pub greedy_actions: bool,
    /// Stop work that cannot finish before this instant (anytime behaviour);
    /// the callee returns [`PolicyError::DeadlineExceeded`].
    #[serde(skip)]
    pub deadline: Option<Instant>,
}

impl Default for DecodeOptions {
    fn default() -> Self {
        Self {
            temperature: 0.0,
            seed: 0,
            max_reasoning_tokens: 96,
            greedy_actions: false,
            deadline: None,
        }
    }
}

/// Wall time per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimings {
    pub prefill_ms: f64,
    pub decode_ms: f64,
    pub total_ms: f64,
}

impl StageTimings {
    /// A prefill followed by a decode on one thread: the total is their sum.
    pub fn sequential(prefill_ms: f64, decode_ms: f64) -> Self {
        Self {
            prefill_ms,
            decode_ms,
            total_ms: prefill_ms + decode_ms,
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TokenCounts {
    pub prompt: usize,
    pub reasoning: usize,
    pub action: usize,
}

/// What one planning call returns.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlanOutput {
    pub mode: Mode,
    /// H future waypoints u_{t+k|t}, k = 1..H, body frame of x_t.
    pub waypoints: Vec<Waypoint>,
    /// The chain of thought (slow mode only).
    pub reasoning: Option<String>,
    /// h_last^(L): final-layer state of the last input token, from the same prefill
    /// that started generation.
    pub embedding: Vec<f32>,
    pub tokens: TokenCounts,
    pub timings: StageTimings,
}

/// One decision's result from [`Policy::plan_batch`]: the plan plus, where the backend
/// has one, a scene-level embedding (e.g. the mean final-layer state of the image tokens,
/// used by the AESOP baseline).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BatchPlan {
    pub plan: PlanOutput,
    pub scene_embedding: Option<Vec<f32>>,
}

/// Static facts about a policy.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyInfo {
    pub name: String,
    /// Dimension d of the terminal embedding.
    pub embedding_dim: usize,
    /// Whether slow mode runs on the same weights (θ_b = θ_s), so a prefilled
    /// shared context can be reused by the slow instruction.
    pub supports_slow: bool,
}

/// A context that has been prefilled with the fast instruction l_b: it holds the
/// terminal embedding (for the governor) and whatever cache the backend keeps, so the
/// caller can then decode fast, or slow reusing the shared image+history prefix.
pub trait Prefilled: Send {
    fn embedding(&self) -> &[f32];
    fn prefill_ms(&self) -> f64;
    /// Decode the waypoints under l_b from the cached prefill.
    fn decode_fast(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError>;
    /// Decode chain of thought + waypoints under l_s, reusing the shared-context cache
    /// where the weights are shared. Errors with `Unsupported` where they are not.
    fn decode_slow(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError>;
}

/// A vision-language-action policy.
pub trait Policy: Send + Sync {
    fn info(&self) -> PolicyInfo;
    /// A digest of what determines this policy's outputs (e.g. its weights), where the
    /// backend knows one: the provenance of resumable work. `None` (the default) makes
    /// callers fall back to a digest of the policy's outputs on a probe input.
    fn fingerprint(&self) -> Option<u64> {
        None
    }
    /// One complete call: prefill + decode in `mode`.
    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError>;
    /// Prefill the shared context and l_b, returning the embedding and a resumable state.
    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError>;
    /// A continuous batch over this policy, where the backend batches decodes (the
    /// default: none, callers plan one context at a time).
    fn decode_batch(&self) -> Option<Box<dyn DecodeBatch + '_>> {
        None
    }
    /// Many complete calls at once (offline scoring): the outer error fails the batch,
    /// the inner ones are per decision (e.g. an unparseable chain of thought). Backends
    /// that batch on the device override this; the default plans one context at a time.
    /// A batched backend's per-decision timings are its batch wall times divided by the
    /// batch size (throughput, not single-call latency).
    fn plan_batch(
        &self,
        ctxs: &[Context],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        Ok(ctxs
            .iter()
            .map(|c| {
                self.plan(c, mode, opts).map(|plan| BatchPlan {
                    plan,
                    scene_embedding: None,
                })
            })
            .collect())
    }
}

/// Identifies a parked prefill or a running decode in a [`DecodeBatch`].
pub type SeqId = u64;

/// Decodes that finished at a [`DecodeBatch::step`], each with its plan or error.
pub type Decoded = Vec<(SeqId, Result<PlanOutput, PolicyError>)>;

/// A context prefilled into a [`DecodeBatch`] under l_b and parked there until released.
#[derive(Debug, Clone)]
pub struct Parked {
    pub id: SeqId,
    /// h_last^(L) of the l_b prefill (the governor's input).
    pub embedding: Vec<f32>,
    /// Wall time of the batched prefill this context was part of.
    pub prefill_ms: f64,
}

/// Continuous batching (the server's batched decoding): contexts are prefilled together
/// and parked under l_b; a parked context starts fast or slow (l_s after the shared
/// prefix) decodes — several, e.g. the eager fast plan beside the slow one — and every
/// running decode advances one token per [`DecodeBatch::step`], decodes joining and
/// leaving between steps. Each decode's result equals the single call's
/// ([`Prefilled::decode_fast`] / [`Prefilled::decode_slow`]); a decode past its
/// `DecodeOptions::deadline` leaves with [`PolicyError::DeadlineExceeded`].
pub trait DecodeBatch: Send {
    /// Prefills `ctxs` under l_b in one batched forward; each is parked.
    fn prefill(&mut self, ctxs: &[&Context]) -> Result<Vec<Parked>, PolicyError>;
    /// Starts a decode of parked `parked` in `mode`; the prefill stays parked.
    fn start(
        &mut self,
        parked: SeqId,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<SeqId, PolicyError>;
    /// One token of every running decode; returns the decodes that finished.
    fn step(&mut self) -> Result<Decoded, PolicyError>;
    /// Drops a running decode or a parked prefill.
    fn release(&mut self, id: SeqId);
    /// Rows decoding now (the batch size of the next step; a consensus decode counts its
    /// samples).
    fn running(&self) -> usize;
    /// Rows a decode started in `mode` with `opts` runs (a consensus slow decode runs one
    /// per sample).
    fn rows_per_decode(&self, mode: Mode, opts: &DecodeOptions) -> usize {
        let _ = (mode, opts);
        1
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("deadline exceeded during {stage}")]
    DeadlineExceeded { stage: &'static str },
    #[error("model output does not parse: {reason} (text: {text:?})")]
    Unparseable { reason: String, text: String },
    #[error("{0} is not supported by this policy")]
    Unsupported(&'static str),
    #[error("model: {0}")]
    Model(String),
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: String, reason: String },
    #[error("input: {0}")]
    Input(String),
    /// A remote engine's failure (HTTP status, timeout, malformed body, missing hidden
    /// state); the source is the backend's typed error (`gvla_remote::RemoteError`).
    #[error("remote engine: {0}")]
    Remote(#[source] Box<dyn std::error::Error + Send + Sync>),
    #[error("io {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// candle errors surface as [`PolicyError::Model`].
pub(crate) fn model_err(e: candle_core::Error) -> PolicyError {
    PolicyError::Model(e.to_string())
}
