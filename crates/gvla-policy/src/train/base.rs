//! `train_base`: the fast policy π_b from scratch — codebook and tokenizer fitted on the
//! training set, then next-token training on l_b sequences (waypoint tokens only).

use crate::api::model_err;
use crate::api::PolicyError;
use crate::baselines::constant_velocity;
use crate::model::params::Params;
use crate::tokens::codebook::Codebook;
use crate::tokens::cot::{CotLabeller, TemplateLabeller};
use crate::tokens::tokenizer::Tokenizer;
use crate::train::config::{TrainConfig, TrainReport};
use crate::train::examples::{fast_example, prepare_decisions};
use crate::train::run::{run_job, Job};
use crate::vla::card::CardData;
use crate::vla::micro_vla::PolicyMeta;
use candle_core::Device;
use gvla_core::{Horizons, Progress, Waypoint};
use gvla_data::Decision;
use std::path::Path;

pub(crate) fn check_nonempty(what: &str, d: &[Decision]) -> Result<(), PolicyError> {
    if d.is_empty() {
        Err(PolicyError::Input(format!("{what}: no decisions")))
    } else {
        Ok(())
    }
}

/// Mean quantisation-only ADE of a codebook over decisions.
pub fn codebook_ade(book: &Codebook, decisions: &[Decision]) -> f64 {
    let mut sum = 0.0;
    for d in decisions {
        let codes = book.encode(&d.history, &d.future);
        if let Some(w) = book.decode(&d.history, &codes) {
            sum += gvla_core::ade(&w, &d.future).unwrap_or(0.0);
        }
    }
    sum / decisions.len().max(1) as f64
}

/// Constant-velocity mean ADE on the same decisions (the sanity floor reported beside
/// every validation number).
pub fn cv_ade(decisions: &[Decision]) -> f64 {
    let sum: f64 = decisions
        .iter()
        .map(|d| {
            let p = constant_velocity(&d.history, d.future.len());
            gvla_core::ade(&p, &d.future).unwrap_or(0.0)
        })
        .sum();
    sum / decisions.len().max(1) as f64
}

/// Trains π_b on `train`, validating on (a prefix of) `val`; writes a loadable model
/// directory into `out` (and `out/checkpoint/` for resume). `horizons` are those of the
/// decisions' dataset (its `meta.json`).
pub fn train_base(
    cfg: &TrainConfig,
    horizons: &Horizons,
    train: &[Decision],
    val: &[Decision],
    out: &Path,
    progress: &dyn Progress,
) -> Result<TrainReport, PolicyError> {
    train_base_until(cfg, horizons, train, val, out, progress, None)
}

/// The codebook and tokenizer of π_b, fitted on the training decisions.
fn fit_vocabulary(cfg: &TrainConfig, train: &[Decision]) -> (Codebook, Tokenizer) {
    let book = Codebook::fit(
        cfg.codebook_step,
        train
            .iter()
            .map(|d| (d.history.as_slice(), d.future.as_slice())),
    );
    // The word vocabulary is fixed now, from the labeller's text on every training
    // decision, so the reasoner can post-train the same embedding table.
    let labeller = TemplateLabeller;
    let mut texts: Vec<String> = train.iter().map(|d| labeller.label(d)).collect();
    texts.extend(labeller.vocabulary());
    let tok = Tokenizer::fit(book.len() as u32, texts.iter().map(String::as_str));
    (book, tok)
}

pub(crate) fn train_base_until(
    cfg: &TrainConfig,
    horizons: &Horizons,
    train: &[Decision],
    val: &[Decision],
    out: &Path,
    progress: &dyn Progress,
    stop_after: Option<usize>,
) -> Result<TrainReport, PolicyError> {
    cfg.model.validate().map_err(PolicyError::Input)?;
    check_nonempty("training set", train)?;
    check_nonempty("validation set", val)?;
    let horizons = horizons.clone();
    let train = cfg.capped(train);
    let val = &val[..val.len().min(cfg.val_max.max(1))];
    let (book, tok) = fit_vocabulary(cfg, train);
    let mut model = cfg.model.clone();
    model.vocab_size = tok.vocab_size();
    model.history_tokens = horizons.past_steps() - 1;
    let cfg = TrainConfig {
        model,
        ..cfg.resolved(train.len())
    };
    let items = prepare_decisions(train, &cfg.model, &horizons)?;
    let val_items = prepare_decisions(val, &cfg.model, &horizons)?;
    let val_future: Vec<Vec<Waypoint>> = val.iter().map(|d| d.future.clone()).collect();
    let examples = train
        .iter()
        .enumerate()
        .map(|(i, d)| fast_example(i, d, &tok, &book))
        .collect();
    let params =
        Params::init(&cfg.model.param_specs(), cfg.seed, &Device::Cpu).map_err(model_err)?;
    let report = TrainReport {
        stage: "base".into(),
        train_decisions: train.len(),
        train_examples: train.len(),
        val_decisions: val.len(),
        codebook_ade: codebook_ade(&book, train),
        val_cv_ade: cv_ade(val),
        ..TrainReport::default()
    };
    tracing::info!(
        codes = book.len(),
        vocab = tok.vocab_size(),
        codebook_ade = report.codebook_ade,
        val_cv_ade = report.val_cv_ade,
        params = params.num_params(),
        "base policy: starting"
    );
    let data = CardData::pair(train, val, &horizons)?;
    let job = Job {
        cfg: &cfg,
        params,
        tok,
        book,
        meta: PolicyMeta {
            horizons,
            ..PolicyMeta::default()
        },
        items: &items,
        examples,
        val_items: &val_items,
        val_future: &val_future,
        report,
        stop_after,
        selection: None,
        data,
    };
    run_job(job, out, progress, false)
}
