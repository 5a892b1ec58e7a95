//! Cross-fitted (out-of-fold) base errors for the governor's labels.
//!
//! **Why.** The deployed π_b is trained on every `us` training scene, so its ADE on those
//! scenes is in-sample: it understates the errors π_b makes on scenes it never saw, which
//! are the errors the governor must anticipate at deployment. With K folds over the training
//! *scenes*, fold k's errors come from a copy of π_b trained (same config) on the other
//! K − 1 folds only. The governor still reads the deployed π_b's embeddings; only its labels
//! y = [ADE_oof ≥ ε_90] change, with ε_90 kept at the deployed π_b's in-sample 90th
//! percentile (the one long-tail definition of every report).

use super::pipeline::Layout;
use anyhow::{bail, Result};
use gvla_core::Horizons;
use gvla_data::scene_fold;
use gvla_data::{write_scored, Decision, ScoredDecision};
use gvla_policy::{score_decisions, train_base, MicroVla, ScoreMode, ScoreOptions, TrainConfig};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// What the cross-fitting produced (the stage's cached summary).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CrossFit {
    pub folds: usize,
    pub decisions: usize,
    /// Mean out-of-fold and in-sample base ADE over the same decisions, metres.
    pub oof_ade_mean: f64,
    pub in_sample_ade_mean: f64,
}

/// Trains one base per fold on the other folds and scores the held-out fold with it; writes
/// `scored/us_oof.parquet` (rows of the training decisions, errors out of fold). `horizons`
/// are those of the `us` dataset.
#[allow(clippy::too_many_arguments)]
pub fn run(
    l: &Layout,
    base_cfg: &TrainConfig,
    horizons: &Horizons,
    folds: usize,
    seed: u64,
    train: &[Decision],
    val: &[Decision],
    in_sample: &[ScoredDecision],
    opts: &ScoreOptions,
    progress: bool,
) -> Result<CrossFit> {
    if folds < 2 {
        bail!("governor_label_folds = {folds}: cross-fitting needs at least 2 folds");
    }
    let opts = ScoreOptions {
        mode: ScoreMode::Fast,
        ..opts.clone()
    };
    let jobs = fold_jobs(train, folds, seed)?;
    // The folds are independent and one small training barely uses a second core, so they
    // run side by side (one bar each, stacked); rows are merged in fold order (deterministic).
    let bars = crate::progress::progress(!progress);
    let bars = &*bars;
    let fold =
        |(k, held, fit): &(usize, Vec<Decision>, Vec<Decision>)| -> Result<Vec<ScoredDecision>> {
            tracing::info!(
                fold = k,
                fit = fit.len(),
                held = held.len(),
                "cross-fit base"
            );
            let dir = l.model(&format!("fold{k}"));
            let cfg = TrainConfig {
                seed: base_cfg.seed.wrapping_add(*k as u64 + 1),
                ..base_cfg.clone()
            };
            train_base(&cfg, horizons, fit, val, &dir, bars)?;
            let policy = MicroVla::load(&dir)?;
            let shards = l.shards(&format!("us_oof_fold{k}"));
            let scored =
                score_decisions(&policy, None, held, horizons, &opts, Some(&shards), bars)?;
            Ok(scored.0)
        };
    let parts: Vec<Result<Vec<ScoredDecision>>> = std::thread::scope(|s| {
        let handles: Vec<_> = jobs.iter().map(|j| s.spawn(move || fold(j))).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a cross-fit fold panicked")))
            })
            .collect()
    });
    let mut rows = Vec::with_capacity(train.len());
    for p in parts {
        rows.extend(p?);
    }
    write_scored(&l.scored("us_oof"), &rows)?;
    let oof: HashMap<&str, f64> = rows
        .iter()
        .map(|r| (r.decision_id.as_str(), r.base_ade))
        .collect();
    let pairs: Vec<(f64, f64)> = in_sample
        .iter()
        .filter_map(|r| oof.get(r.decision_id.as_str()).map(|o| (*o, r.base_ade)))
        .collect();
    let n = pairs.len().max(1) as f64;
    Ok(CrossFit {
        folds,
        decisions: rows.len(),
        oof_ade_mean: pairs.iter().map(|p| p.0).sum::<f64>() / n,
        in_sample_ade_mean: pairs.iter().map(|p| p.1).sum::<f64>() / n,
    })
}

/// Fold k, its held-out decisions, and the decisions of the other folds.
type FoldJob = (usize, Vec<Decision>, Vec<Decision>);

/// One [`FoldJob`] per fold.
fn fold_jobs(train: &[Decision], folds: usize, seed: u64) -> Result<Vec<FoldJob>> {
    let mut jobs = Vec::with_capacity(folds);
    for k in 0..folds {
        let (held, fit): (Vec<Decision>, Vec<Decision>) = train
            .iter()
            .cloned()
            .partition(|d| scene_fold(&d.scene_id, folds, seed) == k);
        if held.is_empty() || fit.is_empty() {
            bail!("cross-fit fold {k} of {folds} is empty; use fewer folds or more scenes");
        }
        jobs.push((k, held, fit));
    }
    Ok(jobs)
}

/// The governor's training rows: the deployed base's rows (embeddings) with `base_ade`
/// replaced by the out-of-fold error of the same decision.
pub fn with_oof_errors(
    rows: Vec<ScoredDecision>,
    oof: &[ScoredDecision],
) -> Result<Vec<ScoredDecision>> {
    let by_id: HashMap<&str, f64> = oof
        .iter()
        .map(|r| (r.decision_id.as_str(), r.base_ade))
        .collect();
    rows.into_iter()
        .map(|mut r| match by_id.get(r.decision_id.as_str()) {
            Some(&e) => {
                r.base_ade = e;
                Ok(r)
            }
            None => bail!(
                "decision {} has no out-of-fold error in scored/us_oof.parquet",
                r.decision_id
            ),
        })
        .collect()
}
