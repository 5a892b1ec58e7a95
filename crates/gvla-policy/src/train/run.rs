//! Training loop shared by the base policy and the reasoner: seeded shuffles, linear
//! warm-up then cosine decay, AdamW, validation ADE per epoch, atomic checkpoints every
//! epoch and exact resume from the last one.

use crate::api::{model_err, PolicyError};
use crate::inputs::Prepared;
use crate::model::net::{weighted_nll_sum, MicroVlaNet};
use crate::model::params::Params;
use crate::tokens::codebook::Codebook;
use crate::tokens::tokenizer::Tokenizer;
use crate::train::adam::AdamW;
use crate::train::checkpoint::{finalise, resume, save_checkpoint, Inputs};
use crate::train::config::{EpochReport, TrainConfig, TrainReport};
use crate::train::examples::{make_batch, Example};
use crate::train::shards::{shard_scale, Shards};
use crate::train::validate::{validate_epoch, Selection};
use crate::vla::card::CardData;
use crate::vla::micro_vla::PolicyMeta;
use candle_core::backprop::GradStore;
use gvla_core::{Progress, Waypoint};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Instant;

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
    /// The training and validation sets as the model card names them.
    pub data: (CardData, CardData),
}

/// Runs the loop, writing `out/checkpoint/` each epoch and the final model into `out/`.
pub(crate) fn run_job(
    mut job: Job<'_>,
    out: &Path,
    progress: &dyn Progress,
    slow_val: bool,
) -> Result<TrainReport, PolicyError> {
    let cfg = job.cfg;
    let ck_dir = out.join("checkpoint");
    // Temp files of a killed run's writes (model files, checkpoint files) go first.
    for dir in [out, ck_dir.as_path()] {
        gvla_data::remove_stale_temps(dir).map_err(|e| crate::io::data_err(dir, e))?;
    }
    let mut opt = AdamW::new(&job.params, cfg.weight_decay).map_err(model_err)?;
    let inputs = Inputs::of(&job)?;
    let start_epoch = resume(&mut job, &mut opt, &ck_dir, &inputs)?;
    let steps_per_epoch = job.examples.len().div_ceil(cfg.batch_size.max(1));
    let total_steps = steps_per_epoch * cfg.epochs;
    for epoch in start_epoch..cfg.epochs {
        if job.stop_after.is_some_and(|n| epoch >= n) {
            return Err(PolicyError::Input(format!("stopped after {epoch} epochs")));
        }
        let t0 = Instant::now();
        let (loss_sum, seen) = train_epoch(&job, &mut opt, epoch, total_steps, t0, progress)?;
        let train_s = t0.elapsed().as_secs_f64();
        let v = validate_epoch(&mut job, &ck_dir, epoch, slow_val)?;
        let rep = EpochReport {
            epoch: epoch + 1,
            train_loss: loss_sum / seen.max(1) as f64,
            val_ade: v.fast,
            val_slow_ade: v.slow,
            val_slow_parse_rate: v.parse,
            selection_score: v.selection,
            seconds: t0.elapsed().as_secs_f64(),
            samples_per_s: seen as f64 / train_s,
        };
        log_epoch(&job, &rep);
        job.report.epochs.push(rep);
        job.report.total_s += t0.elapsed().as_secs_f64();
        save_checkpoint(&job, &opt, &ck_dir, epoch, &inputs)?;
    }
    finalise(job, out, &ck_dir)
}

/// One pass over the examples in this epoch's seeded order, one AdamW step per batch;
/// returns (sum of batch loss × batch size, samples seen). `t0` is the epoch's start.
fn train_epoch(
    job: &Job<'_>,
    opt: &mut AdamW,
    epoch: usize,
    total_steps: usize,
    t0: Instant,
    progress: &dyn Progress,
) -> Result<(f64, usize), PolicyError> {
    let cfg = job.cfg;
    let bs = cfg.batch_size.max(1);
    let mut order: Vec<usize> = (0..job.examples.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(
        cfg.seed ^ ((epoch as u64 + 1) * 0x9E37_79B9),
    ));
    let net = MicroVlaNet::new(&cfg.model, &job.params).map_err(model_err)?;
    let task = progress.task(
        &format!("epoch {}/{}", epoch + 1, cfg.epochs),
        job.examples.len().div_ceil(bs) as u64,
    );
    let shards = Shards::new(cfg.grad_shards).map_err(model_err)?;
    let (mut loss_sum, mut seen) = (0.0, 0usize);
    for idx in order.chunks(bs) {
        let exs: Vec<&Example> = idx.iter().map(|&i| &job.examples[i]).collect();
        let (grads, l) = step_grads(job, &net, &shards, &exs).map_err(model_err)?;
        let lr = cfg.lr_at(opt.step, total_steps);
        opt.step(&job.params, &grads, lr, cfg.grad_clip)
            .map_err(model_err)?;
        loss_sum += l * exs.len() as f64;
        seen += exs.len();
        task.set_message(&format!(
            "loss {l:.3} lr {lr:.1e} {:.0} samples/s",
            seen as f64 / t0.elapsed().as_secs_f64()
        ));
        task.advance(1);
    }
    Ok((loss_sum, seen))
}

/// The gradients and the weighted mean loss of one batch, its shards in parallel.
fn step_grads(
    job: &Job<'_>,
    net: &MicroVlaNet,
    shards: &Shards,
    exs: &[&Example],
) -> candle_core::Result<(GradStore, f64)> {
    let total: f64 = exs
        .iter()
        .flat_map(|e| &e.weights)
        .map(|&w| f64::from(w))
        .sum();
    let scale = shard_scale(total);
    let parts = shards.split(exs);
    shards.grads(&job.params, parts.len(), |i| {
        let b = make_batch(parts[i], job.items, &job.cfg.model, &job.tok)?;
        let logits = net.token_logits(&b.patches, &b.history, &b.tokens, &b.positions)?;
        weighted_nll_sum(&logits, &b.targets, &b.weights)? * scale
    })
}

fn log_epoch(job: &Job<'_>, rep: &EpochReport) {
    tracing::info!(
        "{} epoch {}/{}: loss {:.4}, val ADE fast {:.3} m{}{}, {:.1} samples/s, {:.0} s",
        job.report.stage,
        rep.epoch,
        job.cfg.epochs,
        rep.train_loss,
        rep.val_ade,
        rep.val_slow_ade
            .map(|v| format!(", slow {v:.3} m"))
            .unwrap_or_default(),
        rep.val_slow_parse_rate
            .zip(rep.selection_score)
            .map(|(p, s)| format!(" (parsed {:.0}%, selection {s:.4})", 100.0 * p))
            .unwrap_or_default(),
        rep.samples_per_s,
        rep.seconds
    );
}
