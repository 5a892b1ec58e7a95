//! Training loop shared by the base policy and the reasoner: seeded shuffles, linear
//! warm-up then cosine decay, AdamW, validation ADE per epoch, atomic checkpoints every
//! epoch and exact resume from the last one.

use crate::adam::AdamW;
use crate::api::{DecodeOptions, Mode, PolicyError};
use crate::codebook::Codebook;
use crate::decode::model_err;
use crate::examples::{make_batch, Example};
use crate::inputs::Prepared;
use crate::io::write_atomic;
use crate::model::{weighted_cross_entropy, MicroVlaNet, ModelConfig};
use crate::params::Params;
use crate::tokenizer::Tokenizer;
use crate::vla::{
    MicroVla, PolicyMeta, CODEBOOK_FILE, CONFIG_FILE, POLICY_FILE, TOKENIZER_FILE, WEIGHTS_FILE,
};
use gvla_core::Waypoint;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Optimisation settings; saved as `train_config.json` beside the checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    pub preset: String,
    pub model: ModelConfig,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Cosine decay ends at `lr · min_lr_frac`.
    pub min_lr_frac: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub seed: u64,
    /// Validation decisions decoded per epoch (a fixed prefix of the validation set).
    pub val_max: usize,
    /// Bin width of the waypoint codebook, metres.
    pub codebook_step: f64,
    /// Use at most this many training decisions (0 = all).
    pub max_train: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl TrainConfig {
    /// The demo's default: 0.41M parameters, 48-token fast sequences; 3 epochs of ~9.5k
    /// decisions (≈ 28k samples at 55–95 samples/s on 2 cores).
    pub fn full() -> Self {
        Self {
            preset: "full".into(),
            model: ModelConfig::default(),
            epochs: 3,
            batch_size: 32,
            lr: 2e-3,
            min_lr_frac: 0.05,
            warmup_steps: 100,
            weight_decay: 0.05,
            grad_clip: 1.0,
            seed: 17,
            val_max: 512,
            codebook_step: 0.05,
            max_train: 0,
        }
    }

    /// CI preset: a narrower network and fewer samples (≤ ~45 s on 2 cores).
    pub fn quick() -> Self {
        Self {
            preset: "quick".into(),
            model: ModelConfig {
                d_model: 64,
                n_layers: 2,
                ..ModelConfig::default()
            },
            epochs: 3,
            warmup_steps: 30,
            val_max: 128,
            max_train: 2500,
            ..Self::full()
        }
    }

    /// A test-sized network (seconds).
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            model: ModelConfig {
                d_model: 32,
                n_layers: 1,
                n_heads: 2,
                mlp_ratio: 2,
                image_size: 16,
                patch: 8,
                max_seq: 160,
                ..ModelConfig::default()
            },
            epochs: 2,
            batch_size: 8,
            warmup_steps: 5,
            val_max: 16,
            ..Self::full()
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "full" => Some(Self::full()),
            "quick" => Some(Self::quick()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    fn lr_at(&self, step: usize, total: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total.saturating_sub(self.warmup_steps).max(1) as f64;
        let p = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let min = self.lr * self.min_lr_frac;
        min + 0.5 * (self.lr - min) * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// One epoch's numbers.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_ade: f64,
    /// Slow-mode validation ADE (reasoner only), unparseable rows at the base plan's ADE.
    pub val_slow_ade: Option<f64>,
    /// Share of validation rows whose slow output parsed (reasoner only).
    #[serde(default)]
    pub val_slow_parse_rate: Option<f64>,
    /// Checkpoint-selection score (lower is better; see [`Selection`]).
    #[serde(default)]
    pub selection_score: Option<f64>,
    pub seconds: f64,
    pub samples_per_s: f64,
}

/// What a training run produced; saved as `train_report.json`.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TrainReport {
    pub stage: String,
    pub params: usize,
    pub train_decisions: usize,
    pub train_examples: usize,
    pub val_decisions: usize,
    pub epochs: Vec<EpochReport>,
    pub total_s: f64,
    /// Mean quantisation-only ADE of the codebook on the training set (metres).
    pub codebook_ade: f64,
    /// Final validation ADE of the fast mode, and of constant velocity on the same decisions.
    pub final_val_ade: f64,
    pub val_cv_ade: f64,
    pub final_val_slow_ade: Option<f64>,
    /// The reasoner's data mix, in words.
    pub mix: Option<String>,
    pub resumed_from_epoch: Option<usize>,
    /// The epoch whose weights were kept (checkpoint selection), 1-based.
    #[serde(default)]
    pub selected_epoch: Option<usize>,
}

/// Checkpoint selection of the reasoner on validation slow ADE: the kept epoch minimises
/// ½·(slow/base mean ADE on the validation long tail) + ½·(slow/base mean ADE on all
/// validation rows), an unparseable slow row counting at the base plan's ADE (the hybrid's
/// fallback). The first term is the gain where π_s is called for, the second the cost of
/// a false call, in equal parts.
pub(crate) struct Selection {
    /// The base policy's ADE on each validation item.
    pub base_ade: Vec<f64>,
    /// Long tail = base ADE ≥ this (ε_90 of the training decisions).
    pub threshold: f64,
}

impl Selection {
    /// (score, slow ADE per row with the fallback applied, parse rate).
    fn score(&self, slow: &[Option<f64>]) -> (f64, Vec<f64>, f64) {
        let s: Vec<f64> = slow
            .iter()
            .zip(&self.base_ade)
            .map(|(s, b)| s.unwrap_or(*b))
            .collect();
        let parsed = slow.iter().filter(|s| s.is_some()).count() as f64 / slow.len().max(1) as f64;
        let ratio = |keep: &dyn Fn(usize) -> bool| {
            let idx: Vec<usize> = (0..s.len()).filter(|&i| keep(i)).collect();
            let sum = |v: &[f64]| idx.iter().map(|&i| v[i]).sum::<f64>();
            if idx.is_empty() {
                1.0
            } else {
                sum(&s) / sum(&self.base_ade).max(1e-9)
            }
        };
        let tail = ratio(&|i| self.base_ade[i] >= self.threshold);
        let all = ratio(&|_| true);
        (0.5 * tail + 0.5 * all, s, parsed)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ResumeState {
    epochs_done: usize,
    step: usize,
    config: TrainConfig,
    report: TrainReport,
}

/// Everything a run needs besides the loop settings.
pub(crate) struct Job<'a> {
    pub cfg: &'a TrainConfig,
    pub params: Params,
    pub tok: Tokenizer,
    pub book: Codebook,
    pub meta: PolicyMeta,
    pub items: &'a [Prepared],
    pub examples: Vec<Example>,
    pub val_items: &'a [Prepared],
    pub val_future: &'a [Vec<Waypoint>],
    pub report: TrainReport,
    /// Stop after this many epochs as if interrupted (resume tests).
    pub stop_after: Option<usize>,
    /// Keep the best epoch by validation slow ADE (reasoner); `None`: keep the last.
    pub selection: Option<Selection>,
}

/// ADE of `vla` on each prepared validation item under `mode`; `None` where the output did
/// not parse.
pub(crate) fn val_rows(
    vla: &MicroVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    mode: Mode,
) -> Result<Vec<Option<f64>>, PolicyError> {
    let opts = DecodeOptions::default();
    let mut out = Vec::with_capacity(items.len());
    for (chunk, fut) in items.chunks(64).zip(future.chunks(64)) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        let g = vla.generate(&refs, mode, &opts)?;
        for ((row, item), f) in g.rows.iter().zip(chunk).zip(fut) {
            let w = vla
                .book
                .decode(&item.raw_history, &row.codes)
                .filter(|w| row.error.is_none() && w.len() == f.len());
            out.push(w.and_then(|w| gvla_core::ade(&w, f)));
        }
    }
    Ok(out)
}

/// Mean ADE of `vla` over the rows that parsed, and the number that did not.
pub(crate) fn val_ade(
    vla: &MicroVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    mode: Mode,
) -> Result<(f64, usize), PolicyError> {
    let rows = val_rows(vla, items, future, mode)?;
    let ok: Vec<f64> = rows.iter().flatten().copied().collect();
    Ok((
        gvla_core::mean(&ok).unwrap_or(f64::NAN),
        rows.len() - ok.len(),
    ))
}

fn ckpt_err(path: &Path, e: serde_json::Error) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

pub(crate) fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), PolicyError> {
    let bytes = serde_json::to_vec_pretty(v).map_err(|e| ckpt_err(path, e))?;
    write_atomic(path, &bytes)
}

/// Writes a loadable model directory (weights last, so a partial write is not loadable).
pub(crate) fn save_model(dir: &Path, job: &Job<'_>) -> Result<(), PolicyError> {
    write_json(&dir.join(CONFIG_FILE), &job.cfg.model)?;
    write_json(&dir.join(TOKENIZER_FILE), &job.tok)?;
    write_json(&dir.join(CODEBOOK_FILE), &job.book)?;
    write_json(&dir.join(POLICY_FILE), &job.meta)?;
    write_json(&dir.join("train_config.json"), job.cfg)?;
    job.params.save(&dir.join(WEIGHTS_FILE))
}

fn bar(progress: bool, len: u64, epoch: usize, epochs: usize) -> ProgressBar {
    if !progress {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} batches {msg}",
    ) {
        pb.set_style(style);
    }
    pb.set_prefix(format!("epoch {}/{epochs}", epoch + 1));
    pb
}

/// Weights of the best epoch so far under checkpoint selection (in `checkpoint/`).
const BEST_WEIGHTS: &str = "best.safetensors";

/// Runs the loop, writing `out/checkpoint/` each epoch and the final model into `out/`.
pub(crate) fn run_job(
    mut job: Job<'_>,
    out: &Path,
    progress: bool,
    slow_val: bool,
) -> Result<TrainReport, PolicyError> {
    let cfg = job.cfg;
    let ck_dir = out.join("checkpoint");
    let state_path = ck_dir.join("state.json");
    let mut opt = AdamW::new(&job.params, cfg.weight_decay).map_err(model_err)?;
    let mut start_epoch = 0;
    if state_path.exists() {
        let bytes = std::fs::read(&state_path).map_err(|e| crate::io::io_err(&state_path, e))?;
        let st: ResumeState =
            serde_json::from_slice(&bytes).map_err(|e| ckpt_err(&state_path, e))?;
        if st.config != *cfg {
            return Err(PolicyError::Checkpoint {
                path: state_path.display().to_string(),
                reason: "checkpoint was written with a different training config; use another --out or remove it".into(),
            });
        }
        job.params = Params::load(
            &ck_dir.join(WEIGHTS_FILE),
            &cfg.model.param_specs(),
            &candle_core::Device::Cpu,
        )?;
        opt.load(&ck_dir.join("optimizer.safetensors"), st.step)?;
        start_epoch = st.epochs_done;
        job.report = st.report;
        job.report.resumed_from_epoch = Some(start_epoch);
        tracing::info!(epoch = start_epoch, "resuming from checkpoint");
    }
    let bs = cfg.batch_size.max(1);
    let steps_per_epoch = job.examples.len().div_ceil(bs);
    let total_steps = steps_per_epoch * cfg.epochs;
    for epoch in start_epoch..cfg.epochs {
        if job.stop_after.is_some_and(|n| epoch >= n) {
            return Err(PolicyError::Input(format!("stopped after {epoch} epochs")));
        }
        let t0 = Instant::now();
        let mut order: Vec<usize> = (0..job.examples.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            cfg.seed ^ ((epoch as u64 + 1) * 0x9E37_79B9),
        ));
        let net = MicroVlaNet::new(&cfg.model, &job.params).map_err(model_err)?;
        let pb = bar(progress, steps_per_epoch as u64, epoch, cfg.epochs);
        let (mut loss_sum, mut seen) = (0.0, 0usize);
        for idx in order.chunks(bs) {
            let exs: Vec<&Example> = idx.iter().map(|&i| &job.examples[i]).collect();
            let b = make_batch(&exs, job.items, &cfg.model, &job.tok).map_err(model_err)?;
            let logits = net
                .token_logits(&b.patches, &b.history, &b.tokens, &b.positions)
                .map_err(model_err)?;
            let loss =
                weighted_cross_entropy(&logits, &b.targets, &b.weights).map_err(model_err)?;
            let grads = loss.backward().map_err(model_err)?;
            let lr = cfg.lr_at(opt.step, total_steps);
            opt.step(&job.params, &grads, lr, cfg.grad_clip)
                .map_err(model_err)?;
            let l = loss.to_scalar::<f32>().map_err(model_err)? as f64;
            loss_sum += l * exs.len() as f64;
            seen += exs.len();
            pb.set_message(format!(
                "loss {l:.3} lr {lr:.1e} {:.0} samples/s",
                seen as f64 / t0.elapsed().as_secs_f64()
            ));
            pb.inc(1);
        }
        pb.finish_and_clear();
        let train_s = t0.elapsed().as_secs_f64();
        let vla = MicroVla::from_parts(
            cfg.model.clone(),
            &job.params,
            job.tok.clone(),
            job.book.clone(),
            job.meta.clone(),
        )?;
        let (va, _) = val_ade(&vla, job.val_items, job.val_future, Mode::Fast)?;
        let (mut vs, mut parse, mut sel) = (None, None, None);
        if slow_val {
            let rows = val_rows(&vla, job.val_items, job.val_future, Mode::Slow)?;
            if let Some(s) = &job.selection {
                let (score, fell_back, p) = s.score(&rows);
                vs = gvla_core::mean(&fell_back);
                (parse, sel) = (Some(p), Some(score));
            } else {
                vs = gvla_core::mean(&rows.iter().flatten().copied().collect::<Vec<_>>());
            }
        }
        if let Some(score) = sel {
            let best = job
                .report
                .epochs
                .iter()
                .filter_map(|e| e.selection_score)
                .fold(f64::INFINITY, f64::min);
            if score < best {
                job.params.save(&ck_dir.join(BEST_WEIGHTS))?;
                job.report.selected_epoch = Some(epoch + 1);
            }
        }
        let rep = EpochReport {
            epoch: epoch + 1,
            train_loss: loss_sum / seen.max(1) as f64,
            val_ade: va,
            val_slow_ade: vs,
            val_slow_parse_rate: parse,
            selection_score: sel,
            seconds: t0.elapsed().as_secs_f64(),
            samples_per_s: seen as f64 / train_s,
        };
        tracing::info!(
            "{} epoch {}/{}: loss {:.4}, val ADE fast {:.3} m{}{}, {:.1} samples/s, {:.0} s",
            job.report.stage,
            rep.epoch,
            cfg.epochs,
            rep.train_loss,
            va,
            vs.map(|v| format!(", slow {v:.3} m")).unwrap_or_default(),
            parse
                .zip(sel)
                .map(|(p, s)| format!(" (parsed {:.0}%, selection {s:.4})", 100.0 * p))
                .unwrap_or_default(),
            rep.samples_per_s,
            rep.seconds
        );
        job.report.epochs.push(rep);
        job.report.total_s += t0.elapsed().as_secs_f64();
        // Checkpoint: weights and moments first, the state file last (it marks validity).
        job.params.save(&ck_dir.join(WEIGHTS_FILE))?;
        opt.save(&ck_dir.join("optimizer.safetensors"))?;
        write_json(
            &state_path,
            &ResumeState {
                epochs_done: epoch + 1,
                step: opt.step,
                config: cfg.clone(),
                report: job.report.clone(),
            },
        )?;
    }
    let kept = match job.report.selected_epoch {
        Some(e) => {
            job.params = Params::load(
                &ck_dir.join(BEST_WEIGHTS),
                &cfg.model.param_specs(),
                &candle_core::Device::Cpu,
            )?;
            tracing::info!(epoch = e, "kept the best epoch by validation slow ADE");
            job.report.epochs.get(e - 1)
        }
        None => job.report.epochs.last(),
    };
    if let Some(k) = kept {
        job.report.final_val_ade = k.val_ade;
        job.report.final_val_slow_ade = k.val_slow_ade;
    }
    job.report.params = job.params.num_params();
    save_model(out, &job)?;
    write_json(&out.join("train_report.json"), &job.report)?;
    Ok(job.report)
}
