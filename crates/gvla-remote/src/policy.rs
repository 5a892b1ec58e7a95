//! `RemotePolicy`: a [`Policy`] answered by a remote engine through the driving text
//! contract (`gvla_policy::DrivingText`). Latency is the measured wall time of the calls;
//! vLLM's two calls (pooling for h_last, then chat completion) are both counted.

use crate::chat::{chat_answer, chat_body, messages_json, Usage};
use crate::config::{Engine, RemoteConfig, RemoteSpec};
use crate::error::RemoteError;
use crate::transport::Transport;
use crate::{sglang, vllm};
use base64::Engine as _;
use gvla_core::{Context, Horizons};
use gvla_policy::{
    BatchPlan, DecodeOptions, DrivingText, Mode, PlanOutput, Policy, PolicyError, PolicyInfo,
    Prefilled, StageTimings, TokenCounts,
};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

pub struct RemotePolicy {
    engine: Engine,
    url: String,
    config: RemoteConfig,
    text: DrivingText,
    transport: Transport,
    /// d of h_last: configured, or learned from the first answer (0 until then).
    dim: AtomicUsize,
}

/// One decision's request inputs.
struct Request {
    image_url: String,
    ctx: Context,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl RemotePolicy {
    /// A policy on `spec`'s engine planning on `horizons` (those of the data).
    pub fn new(spec: RemoteSpec, horizons: &Horizons) -> Result<Self, RemoteError> {
        Ok(Self {
            transport: Transport::new(&spec.config)?,
            dim: AtomicUsize::new(spec.config.embedding_dim),
            engine: spec.engine,
            url: spec.url,
            config: spec.config,
            text: DrivingText::new(horizons.clone()),
        })
    }

    fn request(&self, ctx: &Context) -> Result<Request, PolicyError> {
        let png = gvla_data::encode_png(ctx.image())
            .map_err(|e| PolicyError::Input(format!("encoding the front image: {e}")))?;
        let b64 = base64::engine::general_purpose::STANDARD.encode(png);
        Ok(Request {
            image_url: format!("data:image/png;base64,{b64}"),
            ctx: ctx.clone(),
        })
    }

    /// Checks h_last against the known dimension (learning it from the first answer).
    fn check_dim(&self, url: &str, h: &[f32]) -> Result<(), RemoteError> {
        let known = self
            .dim
            .compare_exchange(0, h.len(), Ordering::SeqCst, Ordering::SeqCst)
            .unwrap_or_else(|d| d);
        if known != 0 && known != h.len() {
            return Err(RemoteError::Malformed {
                url: url.to_string(),
                reason: format!("hidden state of dimension {}, expected {known}", h.len()),
            });
        }
        if let Some(i) = h.iter().position(|x| !x.is_finite()) {
            return Err(RemoteError::Malformed {
                url: url.to_string(),
                reason: format!("hidden state value {i} is not finite"),
            });
        }
        Ok(())
    }

    /// A chat completion (OpenAI-compatible, vLLM's generate call).
    fn chat(
        &self,
        r: &Request,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<(String, Usage), PolicyError> {
        let url = format!("{}/v1/chat/completions", self.url);
        let messages = messages_json(&self.text.messages(&r.ctx, mode), &r.image_url);
        let max = self.text.max_new_tokens(mode, opts.max_reasoning_tokens);
        let body = chat_body(&self.config.model, messages, max, opts);
        let v = self.transport.post(&url, &body, opts.deadline)?;
        Ok(chat_answer(&url, v, mode)?)
    }

    /// vLLM's pooling call: h_last under l_b.
    fn pool(&self, r: &Request, opts: &DecodeOptions) -> Result<Vec<f32>, PolicyError> {
        let base = self.config.pooling_url.as_deref().unwrap_or(&self.url);
        let url = format!("{}/pooling", base.trim_end_matches('/'));
        let messages = messages_json(&self.text.messages(&r.ctx, Mode::Fast), &r.image_url);
        let body = vllm::pooling_body(&self.config.model, messages);
        let v = self.transport.post(&url, &body, opts.deadline)?;
        let h = vllm::pooled(&url, v)?;
        self.check_dim(&url, &h)?;
        Ok(h)
    }

    /// SGLang's one call: the answer and, in fast mode, h_last.
    fn generate(
        &self,
        r: &Request,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<(String, Usage, Vec<f32>), PolicyError> {
        let url = format!("{}/generate", self.url);
        let prompt = sglang::chatml(&self.text.messages(&r.ctx, mode), &self.config.image_token);
        let max = self.text.max_new_tokens(mode, opts.max_reasoning_tokens);
        let hidden = mode == Mode::Fast;
        let body = sglang::generate_body(prompt, &r.image_url, max, opts, hidden);
        let v = self.transport.post(&url, &body, opts.deadline)?;
        let g = sglang::generated(&url, v, hidden)?;
        let h = g.h_last.unwrap_or_default();
        if hidden {
            self.check_dim(&url, &h)?;
        }
        Ok((g.text, g.usage, h))
    }

    /// The plan of one answer text.
    fn to_plan(
        &self,
        text: &str,
        mode: Mode,
        usage: Usage,
        embedding: Vec<f32>,
        timings: StageTimings,
    ) -> Result<PlanOutput, PolicyError> {
        let a = self.text.parse(text, mode)?;
        // Completion tokens apportioned to the chain of thought by its share of the text.
        let z_len = a.reasoning.as_ref().map_or(0, String::len);
        let reasoning = (usage.completion_tokens * z_len) / text.len().max(1);
        Ok(PlanOutput {
            mode,
            waypoints: a.waypoints,
            reasoning: a.reasoning,
            embedding,
            tokens: TokenCounts {
                prompt: usage.prompt_tokens,
                reasoning,
                action: usage.completion_tokens.saturating_sub(reasoning),
            },
            timings,
        })
    }

    /// The answer part of a call (after any prefill): chat or generate.
    fn answer(
        &self,
        r: &Request,
        mode: Mode,
        opts: &DecodeOptions,
        embedding: Vec<f32>,
        prefill_ms: f64,
    ) -> Result<PlanOutput, PolicyError> {
        if mode == Mode::Slow && !self.config.supports_slow {
            return Err(PolicyError::Unsupported(
                "the slow instruction (supports_slow is off)",
            ));
        }
        let t = Instant::now();
        let (text, usage, h) = match self.engine {
            Engine::Sglang => self.generate(r, mode, opts)?,
            Engine::Openai | Engine::Vllm => {
                let (text, usage) = self.chat(r, mode, opts)?;
                (text, usage, embedding)
            }
        };
        let timings = StageTimings::sequential(prefill_ms, ms_since(t));
        self.to_plan(&text, mode, usage, h, timings)
    }
}

impl Policy for RemotePolicy {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("{}:{}", self.engine.as_str(), self.url),
            embedding_dim: self.dim.load(Ordering::SeqCst),
            supports_slow: self.config.supports_slow,
        }
    }

    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError> {
        let r = self.request(ctx)?;
        let (embedding, prefill_ms) = match (self.engine, mode) {
            (Engine::Vllm, Mode::Fast) => {
                let t = Instant::now();
                let h = self.pool(&r, opts)?;
                (h, ms_since(t))
            }
            _ => (Vec::new(), 0.0),
        };
        self.answer(&r, mode, opts, embedding, prefill_ms)
    }

    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError> {
        let r = self.request(ctx)?;
        let opts = DecodeOptions::default();
        let t = Instant::now();
        let (embedding, fast) = match self.engine {
            // A real prefill: the pooling call.
            Engine::Vllm => (self.pool(&r, &opts)?, None),
            // One-call engines answer at once; the prefill is that whole call.
            Engine::Sglang | Engine::Openai => {
                let plan = self.answer(&r, Mode::Fast, &opts, Vec::new(), 0.0)?;
                (plan.embedding.clone(), Some(plan))
            }
        };
        Ok(Box::new(RemotePrefilled {
            policy: self,
            request: r,
            embedding,
            prefill_ms: ms_since(t),
            fast,
        }))
    }

    /// Up to `max_concurrency` decisions in flight at once (threads; the transport's cap
    /// holds over every caller).
    fn plan_batch(
        &self,
        ctxs: &[Context],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        let width = self.config.max_concurrency.max(1);
        let mut out = Vec::with_capacity(ctxs.len());
        for chunk in ctxs.chunks(width) {
            let plans: Vec<_> = std::thread::scope(|s| {
                let handles: Vec<_> = chunk
                    .iter()
                    .map(|c| s.spawn(move || self.plan(c, mode, opts)))
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|_| {
                            Err(PolicyError::Model("remote call thread panicked".into()))
                        })
                    })
                    .collect()
            });
            out.extend(plans.into_iter().map(|p: Result<PlanOutput, PolicyError>| {
                p.map(|plan| BatchPlan {
                    plan,
                    scene_embedding: None,
                })
            }));
        }
        Ok(out)
    }
}

struct RemotePrefilled<'a> {
    policy: &'a RemotePolicy,
    request: Request,
    embedding: Vec<f32>,
    prefill_ms: f64,
    /// The fast plan of a one-call engine, answered during the prefill.
    fast: Option<PlanOutput>,
}

impl Prefilled for RemotePrefilled<'_> {
    fn embedding(&self) -> &[f32] {
        &self.embedding
    }

    fn prefill_ms(&self) -> f64 {
        self.prefill_ms
    }

    fn decode_fast(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        match self.fast.take() {
            Some(plan) => Ok(plan),
            None => self.policy.answer(
                &self.request,
                Mode::Fast,
                opts,
                self.embedding.clone(),
                self.prefill_ms,
            ),
        }
    }

    fn decode_slow(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        self.policy
            .answer(&self.request, Mode::Slow, opts, Vec::new(), 0.0)
    }
}
