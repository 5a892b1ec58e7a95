//! Benchmarks (not tests): training-step throughput of the micro VLA on synthetic
//! batches (the same shape as `scripts/torch_bench/bench_train.py`), and single-call
//! latency of a policy in both modes with the prefill/decode split.

use crate::api::model_err;
use crate::api::{DecodeOptions, Mode, Policy, PolicyError};
use crate::model::net::{weighted_nll_sum, MicroVlaNet, ModelConfig};
use crate::model::params::Params;
use crate::train::adam::AdamW;
use crate::train::shards::{shard_scale, Shards};
use candle_core::{DType, Device, Tensor};
use gvla_core::Context;
use serde::{Deserialize, Serialize};
use std::time::Instant;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainBench {
    pub params: usize,
    pub batch: usize,
    /// Total sequence length (prefix + tokens).
    pub seq_len: usize,
    pub steps: usize,
    /// Gradient shards per step (`train::shards`).
    pub shards: usize,
    pub samples_per_s: f64,
    pub ms_per_step: f64,
}

/// A synthetic training batch of the benchmark's shape: random patches and history,
/// `tokens` hashed token ids per row at sequential positions, targets equal to the inputs.
pub(crate) struct SyntheticBatch {
    patches: Tensor,
    history: Tensor,
    toks: Tensor,
    tgts: Tensor,
    weights: Tensor,
    pos: Tensor,
    tokens: usize,
}

impl SyntheticBatch {
    /// `weights` per token row (`batch · tokens` of them; `None`: all 1).
    pub(crate) fn new(
        cfg: &ModelConfig,
        batch: usize,
        tokens: usize,
        weights: Option<Vec<f32>>,
    ) -> candle_core::Result<Self> {
        let dev = Device::Cpu;
        let img = (batch, cfg.image_tokens(), cfg.patch_dim());
        let hist = (batch, cfg.history_tokens, cfg.history_features);
        let v = cfg.vocab_size as u32;
        let ids: Vec<u32> = (0..batch * tokens)
            .map(|i| (i as u32).wrapping_mul(2_654_435_761) % v)
            .collect();
        // Sequential positions: the step's cost does not depend on the position layout.
        let p0 = cfg.prefix_len() as u32;
        let pos: Vec<u32> = (0..batch).flat_map(|_| p0..p0 + tokens as u32).collect();
        let weights = weights.unwrap_or_else(|| vec![1.0; batch * tokens]);
        Ok(Self {
            patches: Tensor::randn(0f32, 0.3, img, &dev)?,
            history: Tensor::randn(0f32, 1.0, hist, &dev)?,
            toks: Tensor::from_vec(ids.clone(), (batch, tokens), &dev)?.to_dtype(DType::U32)?,
            tgts: Tensor::from_vec(ids, batch * tokens, &dev)?.to_dtype(DType::U32)?,
            weights: Tensor::from_vec(weights, batch * tokens, &dev)?,
            pos: Tensor::from_vec(pos, (batch, tokens), &dev)?,
            tokens,
        })
    }

    /// The weighted loss sum of the contiguous `rows`, times `scale`.
    pub(crate) fn rows_loss(
        &self,
        net: &MicroVlaNet,
        rows: &[usize],
        scale: f64,
    ) -> candle_core::Result<Tensor> {
        let (at, n) = (rows.first().copied().unwrap_or(0), rows.len());
        let logits = net.token_logits(
            &self.patches.narrow(0, at, n)?,
            &self.history.narrow(0, at, n)?,
            &self.toks.narrow(0, at, n)?,
            &self.pos.narrow(0, at, n)?,
        )?;
        let (ta, tn) = (at * self.tokens, n * self.tokens);
        let (t, w) = (
            self.tgts.narrow(0, ta, tn)?,
            self.weights.narrow(0, ta, tn)?,
        );
        weighted_nll_sum(&logits, &t, &w)? * scale
    }
}

/// Times `steps` full training steps (forward, backward, AdamW) after two warm-up steps,
/// each batch split into `shards` gradient shards as training splits it.
pub fn bench_train(
    cfg: &ModelConfig,
    batch: usize,
    tokens: usize,
    steps: usize,
    shards: usize,
) -> Result<TrainBench, PolicyError> {
    cfg.validate().map_err(PolicyError::Input)?;
    let params = Params::init(&cfg.param_specs(), 0, &Device::Cpu).map_err(model_err)?;
    let net = MicroVlaNet::new(cfg, &params).map_err(model_err)?;
    let mut opt = AdamW::new(&params, 0.05).map_err(model_err)?;
    let f = |e: candle_core::Error| model_err(e);
    let data = SyntheticBatch::new(cfg, batch, tokens, None).map_err(f)?;
    let pool = Shards::new(shards).map_err(f)?;
    let rows: Vec<usize> = (0..batch).collect();
    let parts = pool.split(&rows);
    let scale = shard_scale((batch * tokens) as f64);
    let mut run = || -> Result<(), PolicyError> {
        let (g, _) = pool
            .grads(&params, parts.len(), |i| {
                data.rows_loss(&net, parts[i], scale)
            })
            .map_err(f)?;
        opt.step(&params, &g, 1e-4, 1.0).map_err(f)?;
        Ok(())
    };
    run()?;
    run()?;
    let t = Instant::now();
    for _ in 0..steps {
        run()?;
    }
    let s = t.elapsed().as_secs_f64();
    Ok(TrainBench {
        params: params.num_params(),
        batch,
        seq_len: cfg.prefix_len() + tokens,
        steps,
        shards: pool.count(),
        samples_per_s: (steps * batch) as f64 / s,
        ms_per_step: 1e3 * s / steps.max(1) as f64,
    })
}

/// Medians of one mode's single calls, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ModeLatency {
    pub calls: usize,
    pub prefill_ms: f64,
    pub decode_ms: f64,
    pub total_ms: f64,
    pub total_mean_ms: f64,
    pub total_std_ms: f64,
    pub generated_tokens: f64,
    pub unparseable: usize,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LatencyBench {
    pub policy: String,
    pub fast: ModeLatency,
    pub slow: Option<ModeLatency>,
    /// Slow decode after a shared fast prefill (θ_b = θ_s: `Prefilled::decode_slow`).
    pub slow_after_prefill: Option<ModeLatency>,
    pub slow_fast_ratio: Option<f64>,
}

/// Medians (and mean, spread) of single calls `(prefill, decode, total, generated tokens)`.
pub(crate) fn summarise(v: &[(f64, f64, f64, usize)], unparseable: usize) -> ModeLatency {
    let col = |i: usize| -> Vec<f64> { v.iter().map(|r| [r.0, r.1, r.2][i]).collect() };
    let totals = col(2);
    let mean = gvla_core::mean(&totals).unwrap_or(0.0);
    let var =
        totals.iter().map(|t| (t - mean) * (t - mean)).sum::<f64>() / totals.len().max(1) as f64;
    ModeLatency {
        calls: v.len(),
        prefill_ms: gvla_core::median(&col(0)).unwrap_or(0.0),
        decode_ms: gvla_core::median(&col(1)).unwrap_or(0.0),
        total_ms: gvla_core::median(&totals).unwrap_or(0.0),
        total_mean_ms: mean,
        total_std_ms: var.sqrt(),
        generated_tokens: v.iter().map(|r| r.3 as f64).sum::<f64>() / v.len().max(1) as f64,
        unparseable,
    }
}

/// Single calls on every context (one warm-up call first), fast and — where the policy
/// supports it — slow, directly and after a shared prefill.
pub fn bench_latency(
    policy: &dyn Policy,
    ctxs: &[Context],
    opts: &DecodeOptions,
    slow: bool,
) -> Result<LatencyBench, PolicyError> {
    let Some(first) = ctxs.first() else {
        return Err(PolicyError::Input("no contexts to time".into()));
    };
    policy.plan(first, Mode::Fast, opts)?;
    let mut fast = Vec::new();
    for c in ctxs {
        let p = policy.plan(c, Mode::Fast, opts)?;
        fast.push((
            p.timings.prefill_ms,
            p.timings.decode_ms,
            p.timings.total_ms,
            p.tokens.action,
        ));
    }
    let mut out = LatencyBench {
        policy: policy.info().name,
        fast: summarise(&fast, 0),
        ..LatencyBench::default()
    };
    if !slow {
        return Ok(out);
    }
    let (mut direct, mut shared, mut bad_d, mut bad_s) = (Vec::new(), Vec::new(), 0, 0);
    for c in ctxs {
        match policy.plan(c, Mode::Slow, opts) {
            Ok(p) => direct.push((
                p.timings.prefill_ms,
                p.timings.decode_ms,
                p.timings.total_ms,
                p.tokens.reasoning + p.tokens.action,
            )),
            Err(PolicyError::Unparseable { .. }) => bad_d += 1,
            Err(e) => return Err(e),
        }
        let mut pre = policy.prefill(c)?;
        match pre.decode_slow(opts) {
            Ok(p) => shared.push((
                p.timings.prefill_ms,
                p.timings.decode_ms,
                p.timings.total_ms,
                p.tokens.reasoning + p.tokens.action,
            )),
            Err(PolicyError::Unparseable { .. }) => bad_s += 1,
            Err(PolicyError::Unsupported(_)) => {}
            Err(e) => return Err(e),
        }
    }
    let s = summarise(&direct, bad_d);
    out.slow_fast_ratio = (out.fast.total_ms > 0.0).then(|| s.total_ms / out.fast.total_ms);
    out.slow = Some(s);
    out.slow_after_prefill = (!shared.is_empty()).then(|| summarise(&shared, bad_s));
    Ok(out)
}
