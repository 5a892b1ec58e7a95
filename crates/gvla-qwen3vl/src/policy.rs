//! `Policy` and `Prefilled` for a Qwen3-VL checkpoint, on the driving text contract
//! (`gvla_policy::DrivingText`): the l_b messages are prefilled once, h_last^(L) of their last
//! token is the governor's embedding, fast decoding continues that cache, and slow decoding
//! reuses the shared system + image + history prefix, feeding only l_s's differing tail.

use crate::model::{Qwen3Vl, Sampler, Session};
use gvla_core::{fnv1a64, Context, Horizons};
use gvla_policy::{
    DecodeOptions, DrivingText, Mode, PlanOutput, Policy, PolicyError, PolicyInfo, Prefilled,
    StageTimings, TokenCounts,
};
use std::io::Read;
use std::path::Path;
use std::time::Instant;

/// The `--policy` prefix that names a Qwen3-VL checkpoint directory.
pub const SPEC_PREFIX: &str = "qwen3vl:";

pub struct Qwen3VlPolicy {
    model: Qwen3Vl,
    text: DrivingText,
    fingerprint: u64,
}

impl std::fmt::Debug for Qwen3VlPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Qwen3VlPolicy({:?})", self.model)
    }
}

/// FNV-1a over config.json, tokenizer.json, and each weight file's name, length and first MiB:
/// changes with any re-export, without reading gigabytes at every start.
fn digest(dir: &Path) -> Result<u64, PolicyError> {
    let io = |path: &Path| {
        let p = path.display().to_string();
        move |source| PolicyError::Io { path: p, source }
    };
    let mut h = 0u64;
    let mut files = vec![dir.join("config.json"), dir.join("tokenizer.json")];
    files.extend(crate::weights::shard_files(dir)?);
    for f in files {
        let len = std::fs::metadata(&f).map_err(io(&f))?.len();
        let mut head = Vec::new();
        std::fs::File::open(&f)
            .map_err(io(&f))?
            .take(1 << 20)
            .read_to_end(&mut head)
            .map_err(io(&f))?;
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        h = fnv1a64(name.as_bytes(), h);
        h = fnv1a64(&len.to_le_bytes(), h);
        h = fnv1a64(&head, h);
    }
    Ok(h)
}

impl Qwen3VlPolicy {
    /// A checkpoint directory planning on `horizons` (those of the data it will plan on).
    pub fn load(dir: &Path, horizons: &Horizons) -> Result<Self, PolicyError> {
        Ok(Self {
            model: Qwen3Vl::load(dir)?,
            text: DrivingText::new(horizons.clone()),
            fingerprint: digest(dir)?,
        })
    }

    pub fn model(&self) -> &Qwen3Vl {
        &self.model
    }

    fn prompt_ids(&self, ctx: &Context, mode: Mode) -> Result<crate::model::Prompt, PolicyError> {
        self.model
            .encode_chat(&self.text.messages(ctx, mode), Some(ctx.image()))
    }

    /// Generates and parses an answer in `mode` from a session holding its whole prompt.
    fn answer(
        &self,
        s: &mut Session,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<(PlanOutput, usize), PolicyError> {
        let t0 = Instant::now();
        let max = self.text.max_new_tokens(mode, opts.max_reasoning_tokens);
        let mut sampler = Sampler::new(opts.temperature, opts.seed);
        let mut late = false;
        let mut done = |ids: &[u32]| {
            if opts.deadline.is_some_and(|d| Instant::now() >= d) {
                late = true;
                return true;
            }
            self.model
                .detokenize(ids)
                .is_ok_and(|t| self.text.stop_at(&t).is_some())
        };
        let ids = self.model.generate(s, max, &mut sampler, &mut done)?;
        if late {
            return Err(PolicyError::DeadlineExceeded { stage: "decode" });
        }
        let text = self.model.detokenize(&ids)?;
        let answer = self.text.parse(&text, mode)?;
        let plan = PlanOutput {
            mode,
            waypoints: answer.waypoints,
            reasoning: answer.reasoning,
            embedding: Vec::new(),
            tokens: TokenCounts::default(),
            timings: StageTimings::sequential(0.0, t0.elapsed().as_secs_f64() * 1e3),
        };
        Ok((plan, ids.len()))
    }
}

/// A prefilled l_b prompt.
pub struct QwenPrefilled<'a> {
    policy: &'a Qwen3VlPolicy,
    ctx: Context,
    fast_ids: Vec<u32>,
    session: Session,
    embedding: Vec<f32>,
    prefill_ms: f64,
}

impl QwenPrefilled<'_> {
    fn finish(
        &self,
        mut plan: PlanOutput,
        prompt: usize,
        generated: usize,
        prefill_ms: f64,
    ) -> PlanOutput {
        plan.embedding = self.embedding.clone();
        let reasoning = plan
            .reasoning
            .as_deref()
            .and_then(|z| self.policy.model.tokenize(z).ok())
            .map_or(0, |ids| ids.len().min(generated));
        plan.tokens = TokenCounts {
            prompt,
            reasoning,
            action: generated - reasoning,
        };
        plan.timings = StageTimings::sequential(prefill_ms, plan.timings.decode_ms);
        plan
    }
}

impl Prefilled for QwenPrefilled<'_> {
    fn embedding(&self) -> &[f32] {
        &self.embedding
    }
    fn prefill_ms(&self) -> f64 {
        self.prefill_ms
    }

    fn decode_fast(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        let mut s = self.session.clone();
        let (plan, n) = self.policy.answer(&mut s, Mode::Fast, opts)?;
        Ok(self.finish(plan, self.fast_ids.len(), n, self.prefill_ms))
    }

    fn decode_slow(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        let t0 = Instant::now();
        let m = &self.policy.model;
        let slow = self.policy.prompt_ids(&self.ctx, Mode::Slow)?;
        let shared = self
            .fast_ids
            .iter()
            .zip(&slow.ids)
            .take_while(|(a, b)| a == b)
            .count()
            .min(slow.ids.len() - 1);
        let image = m.cfg.image_token_id;
        let tail_has_image = slow.ids[shared..].contains(&image);
        let mut s = if shared == 0 || tail_has_image {
            m.prefill(&slow)?
        } else {
            let mut s = self.session.clone();
            m.rewind(&mut s, shared)?;
            m.extend(&mut s, &slow.ids[shared..])?;
            s
        };
        let extra_ms = t0.elapsed().as_secs_f64() * 1e3;
        let (plan, n) = self.policy.answer(&mut s, Mode::Slow, opts)?;
        Ok(self.finish(plan, slow.ids.len(), n, self.prefill_ms + extra_ms))
    }
}

impl Policy for Qwen3VlPolicy {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("{SPEC_PREFIX}{}", self.model.dir().display()),
            embedding_dim: self.model.hidden_size(),
            supports_slow: true,
        }
    }

    fn fingerprint(&self) -> Option<u64> {
        Some(self.fingerprint)
    }

    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError> {
        let mut p = self.prefill(ctx)?;
        match mode {
            Mode::Fast => p.decode_fast(opts),
            Mode::Slow => p.decode_slow(opts),
        }
    }

    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError> {
        let t0 = Instant::now();
        let prompt = self.prompt_ids(ctx, Mode::Fast)?;
        let session = self.model.prefill(&prompt)?;
        Ok(Box::new(QwenPrefilled {
            policy: self,
            ctx: ctx.clone(),
            embedding: session.h_last()?,
            fast_ids: prompt.ids,
            session,
            prefill_ms: t0.elapsed().as_secs_f64() * 1e3,
        }))
    }
}
