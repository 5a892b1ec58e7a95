//! Files of a training run: the model directory, and the per-epoch checkpoint (weights,
//! AdamW moments, then `state.json` last) from which an interrupted run resumes exactly.
//!
//! Crash consistency: each epoch's weights and moments go to files named by the epoch, and
//! `state.json` (written atomically, last) names the epoch whose files are complete, so a
//! run killed at any point resumes from the last finished epoch to the identical model.
//! Provenance: `state.json` also holds a fingerprint of the run's inputs (the prepared
//! training and validation data, the examples, vocabulary and initial weights), and a
//! resume whose inputs differ is refused naming what changed.

use crate::api::PolicyError;
use crate::io::write_atomic;
use crate::model::params::Params;
use crate::train::adam::AdamW;
use crate::train::config::{TrainConfig, TrainReport};
use crate::train::run::Job;
use crate::vla::card::ModelCard;
use crate::vla::micro_vla::{write_model_files, CODEBOOK_FILE, POLICY_FILE, WEIGHTS_FILE};
use gvla_core::fnv1a64;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ResumeState {
    epochs_done: usize,
    step: usize,
    config: TrainConfig,
    report: TrainReport,
    /// Absent in checkpoints written before provenance existed (refused on resume).
    #[serde(default)]
    inputs: Option<Inputs>,
}

/// Digests (FNV-1a 64, hex) of what a training run's result depends on besides its config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Inputs {
    /// Training items (image patches, histories) and examples (tokens, targets, weights).
    pub train_data: String,
    /// Validation items and futures.
    pub val_data: String,
    /// Tokenizer and codebook.
    pub vocabulary: String,
    /// The weights the run started from (seeded init, or the base policy for a reasoner).
    pub init_weights: String,
}

fn f32_bytes(xs: &[f32]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn u32_bytes(xs: &[u32]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// FNV-1a 64 over items, each field prefixed by its length so boundaries cannot shift.
fn items_digest(items: &[crate::inputs::Prepared], mut h: u64) -> u64 {
    for it in items {
        for b in [&it.patches, &f32_bytes(&it.history)] {
            h = fnv1a64(b, fnv1a64(&(b.len() as u64).to_le_bytes(), h));
        }
    }
    h
}

impl Inputs {
    /// The fingerprint of `job` as it starts (before any resume replaces its weights).
    pub(crate) fn of(job: &Job<'_>) -> Result<Self, PolicyError> {
        let hex = |h: u64| format!("{h:016x}");
        let mut train = items_digest(job.items, job.items.len() as u64);
        for ex in &job.examples {
            train = fnv1a64(&(ex.item as u64).to_le_bytes(), train);
            for b in [
                u32_bytes(&ex.tokens),
                u32_bytes(&ex.targets),
                f32_bytes(&ex.weights),
            ] {
                train = fnv1a64(&b, fnv1a64(&(b.len() as u64).to_le_bytes(), train));
            }
        }
        let mut val = items_digest(job.val_items, job.val_items.len() as u64);
        let futures =
            serde_json::to_vec(job.val_future).map_err(|e| ckpt_err(Path::new("val"), e))?;
        val = fnv1a64(&futures, val);
        let vocab = serde_json::to_vec(&(&job.tok, &job.book))
            .map_err(|e| ckpt_err(Path::new("vocabulary"), e))?;
        Ok(Self {
            train_data: hex(train),
            val_data: hex(val),
            vocabulary: hex(fnv1a64(&vocab, 0)),
            init_weights: hex(job.params.digest().map_err(crate::api::model_err)?),
        })
    }

    /// Names the inputs that differ from `old`, e.g. `training data, initial weights`.
    fn changed(&self, old: &Self) -> Vec<&'static str> {
        [
            (self.train_data != old.train_data, "training data"),
            (self.val_data != old.val_data, "validation data"),
            (self.vocabulary != old.vocabulary, "tokenizer/codebook"),
            (self.init_weights != old.init_weights, "initial weights"),
        ]
        .into_iter()
        .filter_map(|(c, name)| c.then_some(name))
        .collect()
    }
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
    write_model_files(dir, &job.cfg.model, &job.tok)?;
    write_json(&dir.join(CODEBOOK_FILE), &job.book)?;
    write_json(&dir.join(POLICY_FILE), &job.meta)?;
    write_json(&dir.join("train_config.json"), job.cfg)?;
    job.params.save(&dir.join(WEIGHTS_FILE))
}

/// Weights of the best epoch so far under checkpoint selection (in `checkpoint/`).
pub(crate) const BEST_WEIGHTS: &str = "best.safetensors";
/// Written last in each checkpoint, so its presence marks the epoch it names complete.
const STATE_FILE: &str = "state.json";

/// Weights after `epochs_done` epochs (in `checkpoint/`).
fn weights_file(epochs_done: usize) -> String {
    format!("model-e{epochs_done:04}.safetensors")
}

/// AdamW moments after `epochs_done` epochs (in `checkpoint/`).
fn optimizer_file(epochs_done: usize) -> String {
    format!("optimizer-e{epochs_done:04}.safetensors")
}

/// Restores weights, optimiser moments and report from `ck_dir` where an earlier run with
/// the same config and inputs left a checkpoint; returns the first epoch still to train
/// (0 when fresh). A checkpoint of other inputs is refused naming what changed.
pub(crate) fn resume(
    job: &mut Job<'_>,
    opt: &mut AdamW,
    ck_dir: &Path,
    inputs: &Inputs,
) -> Result<usize, PolicyError> {
    let cfg = job.cfg;
    let state_path = ck_dir.join(STATE_FILE);
    if !state_path.exists() {
        return Ok(0);
    }
    let refuse = |what: String| PolicyError::Checkpoint {
        path: state_path.display().to_string(),
        reason: format!(
            "{what}; use another --out, or remove {} to start over",
            ck_dir.display()
        ),
    };
    let bytes = std::fs::read(&state_path).map_err(|e| crate::io::io_err(&state_path, e))?;
    let st: ResumeState = serde_json::from_slice(&bytes).map_err(|e| ckpt_err(&state_path, e))?;
    let Some(old) = &st.inputs else {
        return Err(refuse(
            "checkpoint has no input fingerprint (written by an older version)".into(),
        ));
    };
    let mut changed = inputs.changed(old);
    if st.config != *cfg {
        changed.insert(0, "training config");
    }
    if !changed.is_empty() {
        return Err(refuse(format!(
            "checkpoint was written by a run with other inputs ({} changed)",
            changed.join(", ")
        )));
    }
    let done = st.epochs_done;
    job.params = Params::load(
        &ck_dir.join(weights_file(done)),
        &cfg.model.param_specs(),
        &candle_core::Device::Cpu,
    )?;
    opt.load(&ck_dir.join(optimizer_file(done)), st.step)?;
    job.report = st.report;
    job.report.resumed_from_epoch = Some(done);
    tracing::info!(epoch = done, "resuming from checkpoint");
    Ok(done)
}

/// Checkpoint after `epoch`: this epoch's weights and moments first, the state file last
/// (it names the epoch, so a run killed mid-write resumes from the previous one); then
/// the files of earlier epochs are removed.
pub(crate) fn save_checkpoint(
    job: &Job<'_>,
    opt: &AdamW,
    ck_dir: &Path,
    epoch: usize,
    inputs: &Inputs,
) -> Result<(), PolicyError> {
    let done = epoch + 1;
    job.params.save(&ck_dir.join(weights_file(done)))?;
    opt.save(&ck_dir.join(optimizer_file(done)))?;
    write_json(
        &ck_dir.join(STATE_FILE),
        &ResumeState {
            epochs_done: done,
            step: opt.step,
            config: job.cfg.clone(),
            report: job.report.clone(),
            inputs: Some(inputs.clone()),
        },
    )?;
    let keep = [weights_file(done), optimizer_file(done)];
    for e in std::fs::read_dir(ck_dir)
        .map_err(|e| crate::io::io_err(ck_dir, e))?
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        let epoch_file = name.starts_with("model-e") || name.starts_with("optimizer-e");
        if epoch_file && !keep.contains(&name) {
            // A leftover of an earlier epoch; failing to remove it costs only disk space.
            let _ = std::fs::remove_file(e.path());
        }
    }
    Ok(())
}

/// Restores the selected epoch's weights (if any), records the kept epoch's validation
/// numbers and writes the final model and report into `out`.
pub(crate) fn finalise(
    mut job: Job<'_>,
    out: &Path,
    ck_dir: &Path,
) -> Result<TrainReport, PolicyError> {
    let kept = match job.report.selected_epoch {
        Some(e) => {
            job.params = Params::load(
                &ck_dir.join(BEST_WEIGHTS),
                &job.cfg.model.param_specs(),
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
    ModelCard::of_train(&job.report, &job.cfg.preset, job.data.clone()).write(out)?;
    Ok(job.report)
}
