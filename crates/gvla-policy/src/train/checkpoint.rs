//! Files of a training run: the model directory, and the per-epoch checkpoint (weights,
//! AdamW moments, then `state.json` last) from which an interrupted run resumes exactly.

use crate::api::PolicyError;
use crate::io::write_atomic;
use crate::model::params::Params;
use crate::train::adam::AdamW;
use crate::train::config::{TrainConfig, TrainReport};
use crate::train::run::Job;
use crate::vla::micro_vla::{write_model_files, CODEBOOK_FILE, POLICY_FILE, WEIGHTS_FILE};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ResumeState {
    epochs_done: usize,
    step: usize,
    config: TrainConfig,
    report: TrainReport,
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
/// AdamW moments of the last finished epoch (in `checkpoint/`).
const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Written last in each checkpoint, so its presence marks the others valid.
const STATE_FILE: &str = "state.json";

/// Restores weights, optimiser moments and report from `ck_dir` where an earlier run of the
/// same config left a checkpoint; returns the first epoch still to train (0 when fresh).
pub(crate) fn resume(
    job: &mut Job<'_>,
    opt: &mut AdamW,
    ck_dir: &Path,
) -> Result<usize, PolicyError> {
    let cfg = job.cfg;
    let state_path = ck_dir.join(STATE_FILE);
    if !state_path.exists() {
        return Ok(0);
    }
    let bytes = std::fs::read(&state_path).map_err(|e| crate::io::io_err(&state_path, e))?;
    let st: ResumeState = serde_json::from_slice(&bytes).map_err(|e| ckpt_err(&state_path, e))?;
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
    opt.load(&ck_dir.join(OPTIMIZER_FILE), st.step)?;
    let start_epoch = st.epochs_done;
    job.report = st.report;
    job.report.resumed_from_epoch = Some(start_epoch);
    tracing::info!(epoch = start_epoch, "resuming from checkpoint");
    Ok(start_epoch)
}

/// Checkpoint after `epoch`: weights and moments first, the state file last (it marks
/// validity, so a run killed mid-write resumes from the previous epoch).
pub(crate) fn save_checkpoint(
    job: &Job<'_>,
    opt: &AdamW,
    ck_dir: &Path,
    epoch: usize,
) -> Result<(), PolicyError> {
    job.params.save(&ck_dir.join(WEIGHTS_FILE))?;
    opt.save(&ck_dir.join(OPTIMIZER_FILE))?;
    write_json(
        &ck_dir.join(STATE_FILE),
        &ResumeState {
            epochs_done: epoch + 1,
            step: opt.step,
            config: job.cfg.clone(),
            report: job.report.clone(),
        },
    )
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
    Ok(job.report)
}
