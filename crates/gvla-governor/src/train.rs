//! Training of the governor (§IV-C/D): eq.-10 labels, scene-level validation split,
//! input standardisation fitted on the training split, positive-weighted binary
//! cross-entropy composed from differentiable candle primitives, AdamW, early stopping on
//! validation AUROC, then α calibrated on the validation split. An ensemble's networks train
//! one after another on the same prepared rows (`run_members`).

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use gvla_core::Progress;
use gvla_data::ScoredDecision;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::governor::{member_seed, meta_format, Governor, GovernorConfig, GovernorMeta};
use crate::labels::{epsilon_90, labels};
use crate::mlp::{mean_probabilities, MlpTensors};
use crate::report::{EpochLog, MemberReport, TrainReport};
use crate::roc::auroc;
use crate::router::{check_labels, FitRouter};
use crate::train_data::{Split, TrainData};
use crate::vars::{probabilities, Vars};
use crate::{
    calibrate_fpr, Calibration, GovernorError, MAX_EMBEDDING_DIM, MAX_HIDDEN, MAX_MEMBERS,
};

pub(crate) fn check_config(cfg: &GovernorConfig) -> Result<(), GovernorError> {
    let bad = |field, problem: &str| {
        Err(GovernorError::Config {
            field,
            problem: problem.into(),
        })
    };
    if cfg.hidden == 0 || cfg.hidden > MAX_HIDDEN {
        return bad("hidden", &format!("must be in 1..={MAX_HIDDEN}"));
    }
    if cfg.epochs == 0 || cfg.batch_size == 0 {
        return bad("epochs", "epochs and batch_size must be ≥ 1");
    }
    if !(cfg.val_fraction > 0.0 && cfg.val_fraction < 1.0) {
        return bad("val_fraction", "must be in (0, 1)");
    }
    if !(cfg.lr > 0.0 && cfg.lr.is_finite()) {
        return bad("lr", "must be > 0");
    }
    if cfg.members == 0 || cfg.members > MAX_MEMBERS {
        return bad("members", &format!("must be in 1..={MAX_MEMBERS}"));
    }
    Ok(())
}

/// Runs `f` inside a one-thread rayon pool: candle splits every gemm over all cores, and
/// for these matrix sizes the split costs more than it gains — measured 3× slower at
/// d = 2560 and 15× at d = 64 on the shared 2-core machine (BENCHMARKS.md). Results are
/// identical.
pub(crate) fn on_one_thread<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

/// Trains r_φ on the training region (module docs) with the eq.-10 labels of
/// `cfg.epsilon_90` (or the table's own ε_90) and calibrates α at `cfg.target_fpr` on the
/// held-out validation scenes.
pub fn train_governor(
    train: &[ScoredDecision],
    cfg: &GovernorConfig,
    progress: &dyn Progress,
) -> Result<(Governor, TrainReport), GovernorError> {
    on_one_thread(|| train_inner(train, None, cfg, progress))
}

impl FitRouter for Governor {
    type Config = GovernorConfig;

    /// [`train_governor`] on the given labels (ε_90 as there, recorded in the meta only).
    fn fit(
        train: &[ScoredDecision],
        labels: &[bool],
        cfg: &GovernorConfig,
        progress: &dyn Progress,
    ) -> Result<Self, GovernorError> {
        check_labels(train, labels)?;
        Ok(on_one_thread(|| train_inner(train, Some(labels), cfg, progress))?.0)
    }
}

/// The embedding length d, the same on every row.
fn embedding_dim(train: &[ScoredDecision]) -> Result<usize, GovernorError> {
    let d = train
        .first()
        .map(|r| r.embedding.len())
        .ok_or_else(|| GovernorError::Empty {
            what: "training table".into(),
        })?;
    if let Some((row, r)) = train
        .iter()
        .enumerate()
        .find(|(_, r)| r.embedding.len() != d)
    {
        return Err(GovernorError::Dimension {
            row,
            decision_id: r.decision_id.clone(),
            len: r.embedding.len(),
            expected: d,
        });
    }
    Ok(d)
}

/// ε_90 of eq. 10: the configured one, else the table's own.
fn resolve_epsilon_90(
    train: &[ScoredDecision],
    cfg: &GovernorConfig,
) -> Result<f64, GovernorError> {
    match cfg.epsilon_90 {
        Some(e) if e.is_finite() => Ok(e),
        Some(e) => Err(GovernorError::Config {
            field: "epsilon_90",
            problem: format!("{e} is not finite"),
        }),
        None => epsilon_90(train),
    }
}

/// One network's best weights by validation AUROC, their validation scores, and the
/// epochs that led there.
pub(crate) struct Fit {
    seed: u64,
    best: MlpTensors,
    best_auc: f64,
    best_epoch: usize,
    best_scores: Vec<f64>,
    history: Vec<EpochLog>,
}

/// Where an epoch's rows come from: the in-memory tensors ([`InMemory`]) or passes over a
/// table on disk (`train_stream`). The epoch loop, early stopping and calibration are the
/// same for both.
pub(crate) trait EpochData {
    /// One epoch of AdamW steps over the training rows in an order drawn from `rng`; the
    /// mean minibatch loss.
    fn train_epoch(
        &mut self,
        vars: &Vars,
        opt: &mut AdamW,
        rng: &mut ChaCha8Rng,
        batch_size: usize,
    ) -> Result<f64, GovernorError>;
    /// The network `snap`'s probabilities on the validation rows, in table order.
    fn val_scores(&mut self, snap: &MlpTensors) -> Result<Vec<f64>, GovernorError>;
    /// The validation rows' labels, in table order.
    fn y_val(&self) -> &[bool];
    /// Forgets the minibatch order, so that the next network starts as the first did.
    fn reset_order(&mut self);
}

/// Loss sum and number of AdamW minibatches over `order` (row indices into `x`, `y`, `w`).
pub(crate) fn run_minibatches(
    vars: &Vars,
    opt: &mut AdamW,
    (x, y, w): (&Tensor, &Tensor, &Tensor),
    order: &[u32],
    batch_size: usize,
) -> Result<(f64, usize), GovernorError> {
    let (mut sum, mut batches) = (0.0f64, 0usize);
    for b in order.chunks(batch_size) {
        let idx = Tensor::from_slice(b, b.len(), &Device::Cpu)?;
        let loss = vars.loss(
            &x.index_select(&idx, 0)?,
            &y.index_select(&idx, 0)?,
            &w.index_select(&idx, 0)?,
        )?;
        opt.backward_step(&loss)?;
        sum += f64::from(loss.to_scalar::<f32>()?);
        batches += 1;
    }
    Ok((sum, batches))
}

/// The whole training split in memory, reshuffled globally every epoch.
struct InMemory<'a> {
    data: &'a TrainData,
    order: Vec<u32>,
}

impl EpochData for InMemory<'_> {
    fn train_epoch(
        &mut self,
        vars: &Vars,
        opt: &mut AdamW,
        rng: &mut ChaCha8Rng,
        batch_size: usize,
    ) -> Result<f64, GovernorError> {
        self.order.shuffle(rng);
        let d = self.data;
        let xyw = (&d.x_tr, &d.y_tr, &d.w_tr);
        let (sum, batches) = run_minibatches(vars, opt, xyw, &self.order, batch_size)?;
        Ok(sum / batches.max(1) as f64)
    }

    fn val_scores(&mut self, snap: &MlpTensors) -> Result<Vec<f64>, GovernorError> {
        probabilities(snap, &self.data.x_va)
    }

    fn y_val(&self) -> &[bool] {
        &self.data.y_va
    }

    fn reset_order(&mut self) {
        self.order = (0..self.data.n_tr as u32).collect();
    }
}

/// Every network of the ensemble, one after another from the same data.
pub(crate) fn run_members(
    data: &mut dyn EpochData,
    cfg: &GovernorConfig,
    d: usize,
    progress: &dyn Progress,
) -> Result<Vec<Fit>, GovernorError> {
    (0..cfg.members)
        .map(|k| {
            data.reset_order();
            let label = if cfg.members == 1 {
                "governor epochs".to_string()
            } else {
                format!("governor epochs (network {}/{})", k + 1, cfg.members)
            };
            run_epochs(data, cfg, d, member_seed(cfg.seed, k), (progress, &label))
        })
        .collect()
}

/// One network's epochs until `cfg.epochs` or `cfg.patience` epochs without a better
/// validation AUROC, from the initialisation `seed` (its minibatch order from seed + 1).
fn run_epochs(
    data: &mut dyn EpochData,
    cfg: &GovernorConfig,
    d: usize,
    seed: u64,
    (progress, label): (&dyn Progress, &str),
) -> Result<Fit, GovernorError> {
    let vars = Vars::init(d, cfg.hidden, seed)?;
    let params = ParamsAdamW {
        lr: cfg.lr,
        weight_decay: cfg.weight_decay,
        ..Default::default()
    };
    let mut opt = AdamW::new(vars.vars.clone(), params)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(1));
    let task = progress.task(label, cfg.epochs as u64);
    let mut fit = Fit {
        seed,
        best: vars.snapshot()?,
        best_auc: f64::NEG_INFINITY,
        best_epoch: 0,
        best_scores: Vec::new(),
        history: Vec::new(),
    };
    for epoch in 1..=cfg.epochs {
        let train_loss = data.train_epoch(&vars, &mut opt, &mut rng, cfg.batch_size)?;
        let snap = vars.snapshot()?;
        let scores = data.val_scores(&snap)?;
        let val_auroc = auroc(&scores, data.y_val())?;
        fit.history.push(EpochLog {
            epoch,
            train_loss,
            val_auroc,
        });
        task.set_message(&format!("val AUROC {val_auroc:.4}"));
        task.advance(1);
        if val_auroc > fit.best_auc {
            (fit.best, fit.best_auc, fit.best_epoch) = (snap, val_auroc, epoch);
            fit.best_scores = scores;
        } else if epoch - fit.best_epoch >= cfg.patience {
            break;
        }
    }
    if fit.best_epoch == 0 {
        // No epoch beat -∞ (a NaN AUROC): α comes from the initial weights' scores.
        fit.best_scores = data.val_scores(&fit.best)?;
    }
    Ok(fit)
}

/// What both training paths found before the epochs: the rows' ε_90, labels and split
/// (computed from per-decision scalars only) and the embedding length.
pub(crate) struct Prepared {
    pub eps: f64,
    pub y: Vec<bool>,
    pub split: Split,
    pub d: usize,
}

impl Prepared {
    /// ε_90, the eq.-10 labels (or the given ones) and the scene split of `rows`, whose
    /// embeddings have length `d` (the rows need not carry them).
    pub fn new(
        rows: &[ScoredDecision],
        given_labels: Option<&[bool]>,
        cfg: &GovernorConfig,
        d: usize,
    ) -> Result<Self, GovernorError> {
        check_config(cfg)?;
        let eps = resolve_epsilon_90(rows, cfg)?;
        let y = given_labels.map_or_else(|| labels(rows, eps), <[bool]>::to_vec);
        let split = Split::new(rows, &y, cfg)?;
        Ok(Self { eps, y, split, d })
    }
}

/// The ensemble's validation scores: per row, the networks' mean probability.
fn ensemble_scores(fits: &[Fit]) -> Vec<f64> {
    // Exact narrowing: the scores are f32 probabilities widened.
    let per_net: Vec<Vec<f32>> = fits
        .iter()
        .map(|f| f.best_scores.iter().map(|&s| s as f32).collect())
        .collect();
    mean_probabilities(&per_net)
        .into_iter()
        .map(f64::from)
        .collect()
}

/// The trained governor and its report, each network from its best epoch, with α
/// calibrated on the ensemble's validation scores; `norm` is (pos_weight, mean, std).
pub(crate) fn finish(
    rows: &[ScoredDecision],
    prep: &Prepared,
    fits: Vec<Fit>,
    norm: (f64, Vec<f32>, Vec<f32>),
    cfg: &GovernorConfig,
    t0: Instant,
) -> Result<(Governor, TrainReport), GovernorError> {
    let (split, y_va) = (&prep.split, &prep.split.va);
    let y_va: Vec<bool> = y_va.iter().map(|&i| prep.y[i]).collect();
    let scores = ensemble_scores(&fits);
    let calibration = calibrate_fpr(
        &scores,
        &y_va,
        cfg.target_fpr,
        "validation split of the training table",
    )?;
    let best_val_auroc = match fits.as_slice() {
        [one] => one.best_auc,
        _ => auroc(&scores, &y_va)?,
    };
    let (raws, members): (Vec<MlpTensors>, Vec<MemberReport>) = fits
        .into_iter()
        .map(|f| {
            let report = MemberReport {
                seed: f.seed,
                best_epoch: f.best_epoch,
                best_val_auroc: f.best_auc,
                epochs_run: f.history.len(),
                history: f.history,
            };
            (f.best, report)
        })
        .unzip();
    let report = TrainReport {
        n_train: split.tr.len(),
        n_val: split.va.len(),
        train_scenes: Split::scenes(rows, &split.tr),
        val_scenes: Split::scenes(rows, &split.va),
        train_positives: split.p_tr,
        val_positives: split.p_va,
        pos_weight: norm.0,
        epsilon_90: prep.eps,
        best_val_auroc,
        seconds: t0.elapsed().as_secs_f64(),
        members,
    };
    let meta = GovernorMeta {
        format: meta_format(),
        d: prep.d,
        hidden: cfg.hidden,
        members: raws.len(),
        epsilon_90: prep.eps,
        calibration,
        config: cfg.clone(),
        training: report.clone(),
        provenance: None,
        version: env!("CARGO_PKG_VERSION").to_string(),
    };
    let governor = Governor::from_parts(meta, raws, norm.1, norm.2)?;
    Ok((governor, report))
}

fn train_inner(
    train: &[ScoredDecision],
    given_labels: Option<&[bool]>,
    cfg: &GovernorConfig,
    progress: &dyn Progress,
) -> Result<(Governor, TrainReport), GovernorError> {
    let t0 = Instant::now();
    check_config(cfg)?;
    let d = embedding_dim(train)?;
    let prep = Prepared::new(train, given_labels, cfg, d)?;
    let data = TrainData::new(train, &prep.y, &prep.split, cfg, d)?;
    let mut epochs = InMemory {
        data: &data,
        order: (0..data.n_tr as u32).collect(),
    };
    let fits = run_members(&mut epochs, cfg, d, progress)?;
    let norm = (data.pos_weight, data.mean.clone(), data.std.clone());
    finish(train, &prep, fits, norm, cfg, t0)
}

/// A randomly initialised, untrained governor of the given shape (threshold 0.5): for
/// latency benchmarks only, its scores mean nothing.
pub fn untrained_governor(d: usize, hidden: usize, seed: u64) -> Result<Governor, GovernorError> {
    if d == 0 || hidden == 0 || d > MAX_EMBEDDING_DIM || hidden > MAX_HIDDEN {
        return Err(GovernorError::Config {
            field: "hidden",
            problem: format!(
                "d must be in 1..={MAX_EMBEDDING_DIM} and hidden in 1..={MAX_HIDDEN} \
                 (got d = {d}, hidden = {hidden})"
            ),
        });
    }
    let nan = f64::NAN;
    let calibration = Calibration::manual(0.5, "none (untrained benchmark network)");
    let report = TrainReport {
        n_train: 0,
        n_val: 0,
        train_scenes: 0,
        val_scenes: 0,
        train_positives: 0,
        val_positives: 0,
        pos_weight: nan,
        epsilon_90: nan,
        best_val_auroc: nan,
        seconds: 0.0,
        members: vec![],
    };
    let cfg = GovernorConfig {
        hidden,
        seed,
        members: 1,
        ..Default::default()
    };
    let meta = GovernorMeta {
        format: meta_format(),
        d,
        hidden,
        members: 1,
        epsilon_90: nan,
        calibration,
        config: cfg,
        training: report,
        provenance: Some("untrained benchmark network".into()),
        version: env!("CARGO_PKG_VERSION").to_string(),
    };
    let raw = Vars::init(d, hidden, seed)?.snapshot()?;
    Governor::from_parts(meta, vec![raw], vec![0.0; d], vec![1.0; d])
}
