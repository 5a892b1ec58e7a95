//! [`LatentVla`]: the latent student π_z as a [`Policy`]. `Mode::Slow` is the latent
//! decision (prefix + `SLOW`, M latent steps, one parallel readout); `Mode::Fast` is the
//! backbone's own l_b decoding. [`Policy::prefill`] prefills under l_b exactly like the
//! micro VLA, so the governor embedding (final-layer state of the last input token) is the
//! same quantity, and `decode_slow` continues from the shared image+history cache.

use crate::api::{
    model_err, BatchPlan, DecodeOptions, Mode, PlanOutput, Policy, PolicyError, PolicyInfo,
    Prefilled, StageTimings, TokenCounts,
};
use crate::inputs::{batch_tensors, Prepared};
use crate::latent::config::{LatentConfig, LATENT_FILE};
use crate::latent::net::{plans, LatentNet};
use crate::latent::verbalizer::{Verbalizer, VERBALIZER_FILE};
use crate::model::net::RowKv;
use crate::model::params::Params;
use crate::vla::micro_vla::{MicroVla, WEIGHTS_FILE};
use crate::vla::prefilled::MicroPrefilled;
use candle_core::{Device, Tensor};
use gvla_core::{Context, Waypoint};
use std::path::Path;
use std::time::Instant;

/// A trained latent student.
pub struct LatentVla {
    pub(crate) vla: MicroVla,
    pub(crate) lnet: LatentNet,
    pub(crate) verb: Option<Verbalizer>,
}

/// One batch of latent decisions.
pub(crate) struct LatentGen {
    pub plans: Vec<Option<Vec<Waypoint>>>,
    /// Final-layer state after `SLOW` (the last prompt token), per row.
    pub embeddings: Vec<Vec<f32>>,
    pub prefill_ms: f64,
    pub decode_ms: f64,
}

fn deadline_check(opts: &DecodeOptions, stage: &'static str) -> Result<(), PolicyError> {
    match opts.deadline {
        Some(d) if Instant::now() > d => Err(PolicyError::DeadlineExceeded { stage }),
        _ => Ok(()),
    }
}

impl LatentVla {
    /// Loads a student directory: the micro-VLA files plus `latent.json`, the weights
    /// holding the backbone and the `latent.*` tensors.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let vla = MicroVla::load(dir)?;
        let path = dir.join(LATENT_FILE);
        let bytes = std::fs::read(&path).map_err(|e| crate::io::io_err(&path, e))?;
        let ck = |reason: String| PolicyError::Checkpoint {
            path: path.display().to_string(),
            reason,
        };
        let cfg: LatentConfig = serde_json::from_slice(&bytes).map_err(|e| ck(e.to_string()))?;
        cfg.validate(vla.config()).map_err(ck)?;
        let mut specs = vla.config().param_specs();
        specs.extend(cfg.param_specs(vla.config()));
        let params = Params::load(&dir.join(WEIGHTS_FILE), &specs, &Device::Cpu)?;
        let vparams = cfg
            .verbalizer_specs(vla.config())
            .map(|s| Params::load(&dir.join(VERBALIZER_FILE), &s, &Device::Cpu))
            .transpose()?;
        Self::from_parts(vla, &cfg, &params, vparams.as_ref())
    }

    /// The student on `params` (backbone and `latent.*`), with V_ψ on `vparams` where
    /// `cfg` has a verbalizer.
    pub(crate) fn from_parts(
        vla: MicroVla,
        cfg: &LatentConfig,
        params: &Params,
        vparams: Option<&Params>,
    ) -> Result<Self, PolicyError> {
        let lnet = LatentNet::new(vla.config(), cfg, params).map_err(model_err)?;
        let verb = match (&cfg.verbalizer, vparams) {
            (Some(v), Some(p)) => Some(Verbalizer::new(v, p).map_err(model_err)?),
            (Some(_), None) => return Err(PolicyError::Model("verbalizer weights missing".into())),
            (None, _) => None,
        };
        Ok(Self { vla, lnet, verb })
    }

    pub fn latent_config(&self) -> &LatentConfig {
        &self.lnet.cfg
    }

    /// The backbone as a micro VLA (its l_b / l_s token decoding).
    pub fn backbone(&self) -> &MicroVla {
        &self.vla
    }

    /// Transformer forwards run so far: a latent decision adds M + 2 after its prefill
    /// (`SLOW`, M latents, one readout), whatever K.
    pub fn forward_calls(&self) -> usize {
        self.lnet.forward_calls()
    }

    /// The verbalised latent reasoning of each item: the student's M latents (the same
    /// latent decision as [`Policy::plan`]) written out by V_ψ. Per item, a text that does
    /// not end within the verbalizer's cap is [`PolicyError::Unparseable`]; a student
    /// without a verbalizer is [`PolicyError::Unsupported`].
    pub(crate) fn explain_items(
        &self,
        items: &[&Prepared],
    ) -> Result<Vec<Result<String, PolicyError>>, PolicyError> {
        let v = self
            .verb
            .as_ref()
            .ok_or(PolicyError::Unsupported("verbalising (no verbalizer)"))?;
        let (mut kvs, last) = self.prefill_slow(items)?;
        let mut rows: Vec<&mut RowKv> = kvs.iter_mut().collect();
        let z = self.lnet.think_rows(&mut rows, &last).map_err(model_err)?;
        let texts = v.write(&z, &self.vla.tok).map_err(model_err)?;
        Ok(texts
            .into_iter()
            .map(|t| {
                t.map_err(|text| PolicyError::Unparseable {
                    reason: "the verbalizer did not end its text".into(),
                    text,
                })
            })
            .collect())
    }

    /// One prefill of prefix + `SLOW` for a batch: the rows the latent steps continue
    /// from and the final-layer state of the last input token.
    fn prefill_slow(&self, items: &[&Prepared]) -> Result<(Vec<RowKv>, Tensor), PolicyError> {
        let (patches, history) =
            batch_tensors(items, self.vla.config(), &Device::Cpu).map_err(model_err)?;
        self.lnet
            .prefill_slow_rows(&patches, &history)
            .map_err(model_err)
    }

    /// The verbalised latent reasoning of one decision (see `explain_items`).
    pub fn explain(&self, ctx: &Context) -> Result<String, PolicyError> {
        let item = self.vla.prepare(ctx);
        self.explain_items(&[&item])?
            .into_iter()
            .next()
            .ok_or(PolicyError::Model("empty verbalisation".into()))?
    }

    /// Latent decisions for a batch: one prefill of prefix + `SLOW`, M steps, one readout.
    pub(crate) fn latent_batch(
        &self,
        items: &[&Prepared],
        opts: &DecodeOptions,
    ) -> Result<LatentGen, PolicyError> {
        let t0 = Instant::now();
        let (mut kvs, last) = self.prefill_slow(items)?;
        let embeddings = last.to_vec2::<f32>().map_err(model_err)?;
        let prefill_ms = t0.elapsed().as_secs_f64() * 1e3;
        deadline_check(opts, "prefill")?;
        let t1 = Instant::now();
        let plans = self.finish(&mut kvs, &last, items, opts)?;
        Ok(LatentGen {
            plans,
            embeddings,
            prefill_ms,
            decode_ms: t1.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// From rows ending in `SLOW` and the hidden after it: latents, readout, plans (the
    /// row decoder's step; the rows grow by the latents and the readout).
    fn finish(
        &self,
        kvs: &mut [RowKv],
        last: &Tensor,
        items: &[&Prepared],
        opts: &DecodeOptions,
    ) -> Result<Vec<Option<Vec<Waypoint>>>, PolicyError> {
        let mut rows: Vec<&mut RowKv> = kvs.iter_mut().collect();
        self.lnet.think_rows(&mut rows, last).map_err(model_err)?;
        deadline_check(opts, "latent reasoning")?;
        let r = self.lnet.read_rows(&mut rows).map_err(model_err)?;
        plans(items, &r.residual).map_err(model_err)
    }

    fn to_plan(
        &self,
        plan: Option<Vec<Waypoint>>,
        embedding: Vec<f32>,
        timings: StageTimings,
    ) -> Result<PlanOutput, PolicyError> {
        let waypoints = plan.ok_or_else(|| PolicyError::Unparseable {
            reason: "the latent readout is not finite".into(),
            text: String::new(),
        })?;
        Ok(PlanOutput {
            mode: Mode::Slow,
            tokens: TokenCounts {
                prompt: self.vla.config().prefix_len() + 1,
                reasoning: self.lnet.cfg.latents,
                action: waypoints.len(),
            },
            waypoints,
            reasoning: None,
            embedding,
            timings,
        })
    }

    /// Latent plans of many contexts, `batch` at a time (per-row timings: the batch's wall
    /// times over its size, as in [`MicroVla::plan_many`]).
    pub fn plan_latent_many(
        &self,
        ctxs: &[Context],
        opts: &DecodeOptions,
        batch: usize,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        let mut out = Vec::with_capacity(ctxs.len());
        for chunk in ctxs.chunks(batch.max(1)) {
            let prepared: Vec<Prepared> = chunk.iter().map(|c| self.vla.prepare(c)).collect();
            let refs: Vec<&Prepared> = prepared.iter().collect();
            let g = self.latent_batch(&refs, opts)?;
            let n = chunk.len() as f64;
            let timings = StageTimings {
                prefill_ms: g.prefill_ms / n,
                decode_ms: g.decode_ms / n,
                total_ms: (g.prefill_ms + g.decode_ms) / n,
            };
            for (plan, emb) in g.plans.into_iter().zip(g.embeddings) {
                out.push(self.to_plan(plan, emb, timings).map(|plan| BatchPlan {
                    plan,
                    scene_embedding: None,
                }));
            }
        }
        Ok(out)
    }
}

/// A context prefilled under l_b by the student's backbone.
struct LatentPrefilled<'a> {
    inner: MicroPrefilled<'a>,
    student: &'a LatentVla,
}

impl Prefilled for LatentPrefilled<'_> {
    fn embedding(&self) -> &[f32] {
        &self.inner.embedding
    }

    fn prefill_ms(&self) -> f64 {
        self.inner.prefill_ms
    }

    fn decode_fast(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        self.inner.decode_fast(opts)
    }

    /// The latent decision from the shared prefix: drops l_b, appends `SLOW`, M latents,
    /// one readout. The reported prefill is the shared prefill plus the `SLOW` step.
    fn decode_slow(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        let t = Instant::now();
        let s = self.student;
        // The latents and the readout grow a copy: the prefix row stays as l_b left it.
        let mut row = self.inner.cache.clone();
        row.truncate(s.vla.config().prefix_len());
        let last = s.lnet.step_slow_row(&mut row).map_err(model_err)?;
        let instr_ms = t.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let plan = s
            .finish(
                std::slice::from_mut(&mut row),
                &last,
                &[&self.inner.item],
                opts,
            )?
            .into_iter()
            .next()
            .ok_or(PolicyError::Model("empty latent decode".into()))?;
        let decode_ms = t1.elapsed().as_secs_f64() * 1e3;
        let prefill_ms = self.inner.prefill_ms + instr_ms;
        let timings = StageTimings::sequential(prefill_ms, decode_ms);
        s.to_plan(plan, self.inner.embedding.clone(), timings)
    }
}

impl Policy for LatentVla {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("{}-{}", self.vla.meta().name, self.vla.meta().stage),
            embedding_dim: self.vla.config().d_model,
            supports_slow: true,
        }
    }

    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError> {
        if mode == Mode::Fast {
            return self.vla.plan(ctx, mode, opts);
        }
        let item = self.vla.prepare(ctx);
        let g = self.latent_batch(&[&item], opts)?;
        let timings = StageTimings::sequential(g.prefill_ms, g.decode_ms);
        let (plan, emb) = g
            .plans
            .into_iter()
            .zip(g.embeddings)
            .next()
            .ok_or(PolicyError::Model("empty latent generation".into()))?;
        self.to_plan(plan, emb, timings)
    }

    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError> {
        Ok(Box::new(LatentPrefilled {
            inner: self.vla.prefill_one(ctx)?,
            student: self,
        }))
    }

    fn plan_batch(
        &self,
        ctxs: &[Context],
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<Vec<Result<BatchPlan, PolicyError>>, PolicyError> {
        match mode {
            Mode::Fast => self.vla.plan_many(ctxs, mode, opts, 32),
            Mode::Slow => self.plan_latent_many(ctxs, opts, 32),
        }
    }
}
