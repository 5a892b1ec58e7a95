//! `train_reasoner`: π_s post-trained from the base (paper §IV-B, §IV-D). The mix keeps
//! both modes: the curated long tail (top 10 % base ADE) with chains of thought, repeated;
//! chains of thought on a share of ordinary decisions (so l_s works everywhere); and l_b
//! sequences on a share of all decisions (so the same weights still drive fast).

use crate::api::{DecodeOptions, Mode, PolicyError};
use crate::inputs::Prepared;
use crate::model::params::Params;
use crate::tokens::codebook::Codebook;
use crate::tokens::cot::CotLabeller;
use crate::tokens::tokenizer::Tokenizer;
use crate::tokens::tokenizer::SLOW;
use crate::train::base::{check_nonempty, cv_ade};
use crate::train::config::{TrainConfig, TrainReport};
use crate::train::examples::{
    decision_context, fast_example, prepare_decisions, slow_example, Example,
};
use crate::train::run::{run_job, Job};
use crate::train::self_train::SelfTrainConfig;
use crate::train::validate::Selection;
use crate::vla::card::CardData;
use crate::vla::consensus::Consensus;
use crate::vla::micro_vla::{MicroVla, WEIGHTS_FILE};
use candle_core::Device;
use gvla_core::{Horizons, LongTail, Progress, Waypoint};
use gvla_data::{Decision, ScoredDecision};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReasonerConfig {
    /// Loop settings; the network shape is always the base checkpoint's.
    pub train: TrainConfig,
    /// Copies of each long-tail chain-of-thought example per epoch.
    pub long_tail_repeat: usize,
    /// Share of ordinary decisions that also get a chain-of-thought example.
    pub cot_ordinary_frac: f64,
    /// Share of all decisions that keep an l_b (fast) example.
    pub fast_frac: f64,
    /// Loss weight of the reasoning tokens relative to the waypoint tokens.
    pub cot_weight: f32,
    /// Keep the epoch with the best validation slow ADE (see `train::validate::Selection`), not the last.
    pub select_checkpoint: bool,
    /// Rounds of training on π_s's own best chains after the supervised run (`train::self_train`).
    pub self_train: SelfTrainConfig,
    /// How the trained π_s decodes in slow mode (saved in its `policy.json`; `vla::consensus`).
    pub consensus: Consensus,
}

impl Default for ReasonerConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl ReasonerConfig {
    pub fn full() -> Self {
        Self {
            train: TrainConfig {
                preset: "full".into(),
                epochs: 3,
                lr: 1e-3,
                warmup_steps: 30,
                ..TrainConfig::full()
            },
            long_tail_repeat: 2,
            // 0.2 until session 16; 0.5 chosen on `us` validation (seed 1: π_s +4.1 % → −2.3 %
            // population, −16.2 % → −16.4 % long tail; docs/policy.md "Reasoner data mix").
            cot_ordinary_frac: 0.5,
            fast_frac: 0.1,
            cot_weight: 0.5,
            select_checkpoint: true,
            self_train: SelfTrainConfig::default(),
            consensus: Consensus {
                samples: 8,
                ..Consensus::default()
            },
        }
    }

    pub fn quick() -> Self {
        Self {
            // ~700 examples per epoch: a short warm-up, or the run ends still warming up.
            train: TrainConfig {
                preset: "quick".into(),
                epochs: 5,
                lr: 2e-3,
                warmup_steps: 10,
                val_max: 128,
                ..Self::full().train
            },
            cot_ordinary_frac: 0.3,
            fast_frac: 0.15,
            ..Self::full()
        }
    }

    /// Test-sized: the tiny network needs many short epochs before its chains of thought
    /// end in `ACT` (2 epochs of ~100 examples left every slow output unparseable).
    pub fn tiny() -> Self {
        Self {
            train: TrainConfig {
                epochs: 8,
                ..TrainConfig::tiny()
            },
            cot_ordinary_frac: 0.5,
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
}

/// Base ADE per decision, from a scored table where given, else by running the base
/// (reasoner curation, the latent tier's long tail in `gvla train bench-latent`).
pub fn base_ades(
    base: &MicroVla,
    decisions: &[Decision],
    scored: Option<&[ScoredDecision]>,
) -> Result<Vec<f64>, PolicyError> {
    if let Some(rows) = scored {
        let by_id: HashMap<&str, f64> = rows
            .iter()
            .map(|r| (r.decision_id.as_str(), r.base_ade))
            .collect();
        return decisions
            .iter()
            .map(|d| {
                by_id.get(d.id.as_str()).copied().ok_or_else(|| {
                    PolicyError::Input(format!(
                        "decision {} has no base ADE in the scored table",
                        d.id
                    ))
                })
            })
            .collect();
    }
    let h = &base.meta().horizons;
    let mut out = Vec::with_capacity(decisions.len());
    for chunk in decisions.chunks(256) {
        let ctxs = chunk
            .iter()
            .map(|d| decision_context(d, h))
            .collect::<Result<Vec<_>, _>>()?;
        let plans = base.plan_many(&ctxs, Mode::Fast, &DecodeOptions::default(), 64)?;
        for (p, d) in plans.into_iter().zip(chunk) {
            let w = p?.plan.waypoints;
            out.push(gvla_core::ade(&w, &d.future).unwrap_or(f64::NAN));
        }
    }
    Ok(out)
}

/// Long-tail comparison on a set of decisions: base vs reasoner (slow and fast).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LongTailReport {
    pub n: usize,
    pub threshold_ade: f64,
    pub base_ade: f64,
    pub slow_ade: f64,
    pub reasoner_fast_ade: f64,
    pub all_base_ade: f64,
    pub all_slow_ade: f64,
    pub cv_ade: f64,
}

/// A chain of thought as word tokens for training decision `i`.
pub(crate) type ChainOf<'a> = &'a dyn Fn(usize, &Decision) -> Vec<u32>;

/// The reasoner's training examples (see the module doc) and the mix in words; `ades` is
/// the base ADE of each training decision, `thr` the long tail, `chain` the chain of thought
/// of a slow example (the labeller's, or π_s's own in a self-training round). The decisions
/// drawn depend on the seed only, so every round trains on the same decisions.
#[allow(clippy::too_many_arguments)]
fn reasoner_mix(
    cfg: &ReasonerConfig,
    seed: u64,
    train: &[Decision],
    ades: &[f64],
    thr: LongTail,
    tok: &Tokenizer,
    book: &Codebook,
    chain: ChainOf<'_>,
) -> (Vec<Example>, String) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED);
    let mut examples: Vec<Example> = Vec::new();
    let (mut n_tail, mut n_cot, mut n_fast) = (0, 0, 0);
    for (i, (d, &e)) in train.iter().zip(ades).enumerate() {
        let tail = thr.contains(e);
        if tail || rng.random_bool(cfg.cot_ordinary_frac.clamp(0.0, 1.0)) {
            let ex = slow_example(i, d, &chain(i, d), tok, book, cfg.cot_weight);
            let reps = if tail { cfg.long_tail_repeat.max(1) } else { 1 };
            examples.extend(std::iter::repeat_n(ex, reps));
            if tail {
                n_tail += 1
            } else {
                n_cot += 1
            }
        }
        if rng.random_bool(cfg.fast_frac.clamp(0.0, 1.0)) {
            examples.push(fast_example(i, d, tok, book));
            n_fast += 1;
        }
    }
    let mix = format!(
        "{n_tail} long-tail decisions (base ADE >= eps_90 = {:.2} m) with CoT x{}, {n_cot} ordinary with CoT, {n_fast} fast (l_b) examples; {} examples per epoch",
        thr.epsilon_90, cfg.long_tail_repeat, examples.len()
    );
    (examples, mix)
}

/// The training decisions with a slow example in `examples`, in order.
pub(crate) fn slow_items(examples: &[Example]) -> Vec<usize> {
    let mut idx: Vec<usize> = examples
        .iter()
        .filter(|e| e.tokens.first() == Some(&SLOW))
        .map(|e| e.item)
        .collect();
    idx.dedup();
    idx
}

/// Everything the reasoner's runs share: the base, the data, the long tail.
pub(crate) struct Runs<'a> {
    pub(crate) cfg: &'a ReasonerConfig,
    pub(crate) base: &'a MicroVla,
    pub(crate) base_dir: &'a Path,
    pub(crate) train: &'a [Decision],
    pub(crate) ades: &'a [f64],
    pub(crate) thr: LongTail,
    pub(crate) labeller: &'a dyn CotLabeller,
    pub(crate) items: &'a [Prepared],
    pub(crate) val: &'a [Decision],
    pub(crate) val_items: &'a [Prepared],
    pub(crate) val_future: &'a [Vec<Waypoint>],
    pub(crate) val_base: &'a [f64],
}

impl Runs<'_> {
    /// The mix with `chain` for its slow examples.
    pub(crate) fn mix(&self, seed: u64, chain: ChainOf<'_>) -> (Vec<Example>, String) {
        let (tok, book) = (self.base.tokenizer(), self.base.codebook());
        let (ex, mix) = reasoner_mix(
            self.cfg, seed, self.train, self.ades, self.thr, tok, book, chain,
        );
        (ex, format!("{mix}; labeller {}", self.labeller.name()))
    }

    /// The labeller's chain of thought as word tokens.
    pub(crate) fn labelled(&self, d: &Decision) -> Vec<u32> {
        self.base.tokenizer().encode_text(&self.labeller.label(d))
    }

    /// One training run from `params` on `examples` into `out`.
    pub(crate) fn run(
        &self,
        tcfg: &TrainConfig,
        params: Params,
        examples: Vec<Example>,
        mix: String,
        out: &Path,
        progress: &dyn Progress,
    ) -> Result<TrainReport, PolicyError> {
        let report = TrainReport {
            stage: "reasoner".into(),
            train_decisions: self.train.len(),
            train_examples: examples.len(),
            val_decisions: self.val.len(),
            val_cv_ade: cv_ade(self.val),
            mix: Some(mix),
            ..TrainReport::default()
        };
        let mut meta = self.base.meta().clone();
        meta.stage = "reasoner".into();
        meta.trained_slow = true;
        meta.consensus = self.cfg.consensus;
        let data = CardData::pair(self.train, self.val, &meta.horizons)?;
        let job = Job {
            cfg: tcfg,
            params,
            tok: self.base.tokenizer().clone(),
            book: self.base.codebook().clone(),
            meta,
            items: self.items,
            examples,
            val_items: self.val_items,
            val_future: self.val_future,
            report,
            stop_after: None,
            selection: self.cfg.select_checkpoint.then_some(Selection {
                base_ade: self.val_base.to_vec(),
                long_tail: self.thr,
            }),
            data,
        };
        run_job(job, out, progress, true)
    }

    /// The base's weights with the word positions initialised (the supervised run's start).
    pub(crate) fn initial_params(&self, tcfg: &TrainConfig) -> Result<Params, PolicyError> {
        let params = Params::load(
            &self.base_dir.join(WEIGHTS_FILE),
            &tcfg.model.param_specs(),
            &Device::Cpu,
        )?;
        crate::model::positions::init_word_positions(&params, &tcfg.model)
            .map_err(|e| PolicyError::Model(e.to_string()))?;
        Ok(params)
    }
}

/// Post-trains the reasoner from `base_dir`; `scored` (optional) gives the base ADE of the
/// training decisions (else the base is run on them). Writes a model directory to `out`.
#[allow(clippy::too_many_arguments)]
pub fn train_reasoner(
    cfg: &ReasonerConfig,
    base_dir: &Path,
    train: &[Decision],
    scored: Option<&[ScoredDecision]>,
    val: &[Decision],
    labeller: &dyn CotLabeller,
    out: &Path,
    progress: &dyn Progress,
) -> Result<(TrainReport, LongTailReport), PolicyError> {
    check_nonempty("training set", train)?;
    check_nonempty("validation set", val)?;
    let base = MicroVla::load(base_dir)?;
    let tcfg = TrainConfig {
        model: base.config().clone(),
        ..cfg.train.clone()
    };
    let train = tcfg.capped(train);
    let horizons: Horizons = base.meta().horizons.clone();
    let ades = base_ades(&base, train, scored)?;
    // The curated long tail is THE long tail (gvla_core::LongTail): ε_90 of the base ADE over
    // the training decisions, so curation, the reasoner's report and Table I agree.
    let thr =
        LongTail::fit(&ades).ok_or_else(|| PolicyError::Input("base ADE contains NaN".into()))?;
    let (val, val_base) = validation_subset(&base, val, thr, tcfg.val_max.max(1))?;
    let items = prepare_decisions(train, &tcfg.model, &horizons)?;
    let val_items = prepare_decisions(&val, &tcfg.model, &horizons)?;
    let val_future: Vec<Vec<Waypoint>> = val.iter().map(|d| d.future.clone()).collect();
    let runs = Runs {
        cfg,
        base: &base,
        base_dir,
        train,
        ades: &ades,
        thr,
        labeller,
        items: &items,
        val: &val,
        val_items: &val_items,
        val_future: &val_future,
        val_base: &val_base,
    };
    let (examples, mix) = runs.mix(tcfg.seed, &|_, d| runs.labelled(d));
    tracing::info!("reasoner mix: {mix}");
    let tcfg = tcfg.resolved(examples.len());
    let report = if cfg.self_train.rounds == 0 {
        runs.run(
            &tcfg,
            runs.initial_params(&tcfg)?,
            examples,
            mix,
            out,
            progress,
        )?
    } else {
        crate::train::self_train::self_trained(&runs, &tcfg, out, progress)?
    };
    let reasoner = MicroVla::load(out)?;
    let lt = long_tail(&val_base, &reasoner, &val, &val_items, &val_future, thr)?;
    crate::train::checkpoint::write_json(&out.join("long_tail_report.json"), &lt)?;
    Ok((report, lt))
}

/// The reasoner's validation decisions: up to half of `max` from the validation long tail
/// (base ADE ≥ `thr`, the training ε_90), the rest from the other decisions, in table order;
/// with the base ADE of each. A plain prefix of `max` holds only ~10 % long tail, too few to
/// select a checkpoint on.
fn validation_subset(
    base: &MicroVla,
    val: &[Decision],
    thr: LongTail,
    max: usize,
) -> Result<(Vec<Decision>, Vec<f64>), PolicyError> {
    let ades = base_ades(base, val, None)?;
    let tail: Vec<usize> = (0..val.len())
        .filter(|&i| thr.contains(ades[i]))
        .take(max / 2)
        .collect();
    let rest = max.saturating_sub(tail.len());
    let other = (0..val.len())
        .filter(|&i| !thr.contains(ades[i]))
        .take(rest);
    let mut idx: Vec<usize> = tail.iter().copied().chain(other).collect();
    idx.sort_unstable();
    Ok((
        idx.iter().map(|&i| val[i].clone()).collect(),
        idx.iter().map(|&i| ades[i]).collect(),
    ))
}

/// Compares the modes on the validation long tail: base ADE ≥ `thr`, the ε_90 of the training
/// decisions (the one long-tail definition of every report).
/// `b` is the base ADE of each validation decision (from [`validation_subset`]).
fn long_tail(
    b: &[f64],
    reasoner: &MicroVla,
    val: &[Decision],
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    thr: LongTail,
) -> Result<LongTailReport, PolicyError> {
    let rows = |vla: &MicroVla, mode: Mode| -> Result<Vec<Option<f64>>, PolicyError> {
        crate::train::validate::val_rows(vla, items, future, mode)
    };
    let s: Vec<f64> = rows(reasoner, Mode::Slow)?
        .into_iter()
        .zip(b)
        .map(|(s, &b)| gvla_core::slow_or_fallback(s, b))
        .collect();
    let rf: Vec<f64> = rows(reasoner, Mode::Fast)?
        .into_iter()
        .map(|a| a.unwrap_or(f64::NAN))
        .collect();
    let idx: Vec<usize> = (0..b.len()).filter(|&i| thr.contains(b[i])).collect();
    let mean_at = |v: &[f64]| idx.iter().map(|&i| v[i]).sum::<f64>() / idx.len().max(1) as f64;
    Ok(LongTailReport {
        n: idx.len(),
        threshold_ade: thr.epsilon_90,
        base_ade: mean_at(b),
        slow_ade: mean_at(&s),
        reasoner_fast_ade: mean_at(&rf),
        all_base_ade: gvla_core::mean(b).unwrap_or(f64::NAN),
        all_slow_ade: gvla_core::mean(&s).unwrap_or(f64::NAN),
        cv_ade: cv_ade(val),
    })
}
