//! Training of the governor (§IV-C/D): eq.-10 labels, scene-level validation split,
//! input standardisation fitted on the training split, positive-weighted binary
//! cross-entropy composed from differentiable candle primitives, AdamW, early stopping on
//! validation AUROC, then α calibrated on the validation split.

use std::collections::BTreeSet;
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use gvla_data::ScoredDecision;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::governor::{meta_format, EpochLog, Governor, GovernorConfig, GovernorMeta, TrainReport};
use crate::labels::{epsilon_90, labels};
use crate::mlp::{sigmoid, MlpTensors};
use crate::roc::auroc;
use crate::roc::Rates;
use crate::{calibrate_fpr, Calibration, CalibrationMethod, GovernorError};

fn check_config(cfg: &GovernorConfig) -> Result<(), GovernorError> {
    let bad = |field, problem: &str| {
        Err(GovernorError::Config {
            field,
            problem: problem.into(),
        })
    };
    if cfg.hidden == 0 {
        return bad("hidden", "must be ≥ 1");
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
    Ok(())
}

/// Scene-level split: returns (train indices, validation indices).
pub(crate) fn split_by_scene(
    rows: &[ScoredDecision],
    frac: f64,
    seed: u64,
) -> Result<(Vec<usize>, Vec<usize>), GovernorError> {
    let scenes: BTreeSet<&str> = rows.iter().map(|r| r.scene_id.as_str()).collect();
    let mut scenes: Vec<&str> = scenes.into_iter().collect();
    if scenes.len() < 2 {
        return Err(GovernorError::Config {
            field: "val_fraction",
            problem: format!(
                "a scene-level split needs ≥ 2 scenes, found {}",
                scenes.len()
            ),
        });
    }
    scenes.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_val = ((scenes.len() as f64 * frac).round() as usize).clamp(1, scenes.len() - 1);
    let val: BTreeSet<&str> = scenes[..n_val].iter().copied().collect();
    let (mut tr, mut va) = (Vec::new(), Vec::new());
    for (i, r) in rows.iter().enumerate() {
        if val.contains(r.scene_id.as_str()) {
            va.push(i);
        } else {
            tr.push(i);
        }
    }
    Ok((tr, va))
}

/// Per-feature mean and standard deviation (population, floor 1e-6 → 1 for constants).
fn fit_norm(rows: &[ScoredDecision], idx: &[usize], d: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut m, mut s2) = (vec![0.0f64; d], vec![0.0f64; d]);
    for &i in idx {
        for (j, &x) in rows[i].embedding.iter().enumerate() {
            m[j] += f64::from(x);
        }
    }
    let n = idx.len().max(1) as f64;
    m.iter_mut().for_each(|v| *v /= n);
    for &i in idx {
        for (j, &x) in rows[i].embedding.iter().enumerate() {
            s2[j] += (f64::from(x) - m[j]).powi(2);
        }
    }
    let std = s2
        .iter()
        .map(|v| (v / n).sqrt())
        .map(|s| if s > 1e-6 { s } else { 1.0 });
    (
        m.iter().map(|&v| v as f32).collect(),
        std.map(|v| v as f32).collect(),
    )
}

fn standardised(
    rows: &[ScoredDecision],
    idx: &[usize],
    mean: &[f32],
    std: &[f32],
) -> Result<Tensor, GovernorError> {
    let d = mean.len();
    let mut x = Vec::with_capacity(idx.len() * d);
    for &i in idx {
        x.extend(
            rows[i]
                .embedding
                .iter()
                .zip(mean.iter().zip(std))
                .map(|(v, (m, s))| (v - m) / s),
        );
    }
    Ok(Tensor::from_slice(&x, (idx.len(), d), &Device::Cpu)?)
}

/// nn.Linear's default init U(−1/√fan_in, 1/√fan_in), from our seeded generator.
fn uniform_var(
    rng: &mut ChaCha8Rng,
    shape: (usize, usize),
    fan_in: usize,
) -> Result<Var, GovernorError> {
    let b = 1.0 / (fan_in as f32).sqrt();
    let data: Vec<f32> = (0..shape.0 * shape.1)
        .map(|_| rng.random_range(-b..b))
        .collect();
    Ok(Var::from_tensor(&Tensor::from_slice(
        &data,
        shape,
        &Device::Cpu,
    )?)?)
}

pub(crate) struct Vars {
    pub vars: Vec<Var>,
}

impl Vars {
    pub fn init(d: usize, h: usize, seed: u64) -> Result<Self, GovernorError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let vars = vec![
            uniform_var(&mut rng, (h, d), d)?,
            uniform_var(&mut rng, (1, h), d)?,
            uniform_var(&mut rng, (h, h), h)?,
            uniform_var(&mut rng, (1, h), h)?,
            uniform_var(&mut rng, (1, h), h)?,
            uniform_var(&mut rng, (1, 1), h)?,
        ];
        Ok(Self { vars })
    }

    /// Current weights as plain tensors (biases flattened), detached from the graph.
    pub fn snapshot(&self) -> Result<MlpTensors, GovernorError> {
        let c = |i: usize| -> Result<Tensor, GovernorError> {
            Ok(self.vars[i].as_tensor().detach().copy()?)
        };
        Ok(MlpTensors {
            w1: c(0)?,
            b1: c(1)?.flatten_all()?,
            w2: c(2)?,
            b2: c(3)?.flatten_all()?,
            w3: c(4)?,
            b3: c(5)?.flatten_all()?,
        })
    }

    fn live(&self) -> Result<MlpTensors, GovernorError> {
        let t = |i: usize| self.vars[i].as_tensor().clone();
        Ok(MlpTensors {
            w1: t(0),
            b1: t(1).flatten_all()?,
            w2: t(2),
            b2: t(3).flatten_all()?,
            w3: t(4),
            b3: t(5).flatten_all()?,
        })
    }

    /// Weighted BCE on logits: Σ w·(softplus(z) − y·z) / Σ w, with
    /// softplus(z) = relu(z) + log(1 + exp(−|z|)) — only ops that have a backward pass.
    pub fn loss(&self, x: &Tensor, y: &Tensor, w: &Tensor) -> Result<Tensor, GovernorError> {
        let z = self.live()?.logits(x)?;
        let softplus = (z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        let per = (softplus - (y * &z)?)?;
        Ok(((per * w)?.sum_all()? / w.sum_all()?.to_scalar::<f32>()? as f64)?)
    }
}

fn probabilities(t: &MlpTensors, x: &Tensor) -> Result<Vec<f64>, GovernorError> {
    let n = x.dim(0)?;
    let mut out = Vec::with_capacity(n);
    let mut start = 0;
    while start < n {
        let len = 4096.min(n - start);
        let z = t.logits(&x.narrow(0, start, len)?)?.to_vec1::<f32>()?;
        out.extend(z.into_iter().map(|v| f64::from(sigmoid(v))));
        start += len;
    }
    Ok(out)
}

/// Trains r_φ on the training region (module docs) and calibrates α at
/// `cfg.target_fpr` on the held-out validation scenes.
///
/// Runs inside a one-thread rayon pool: candle splits every gemm over all cores, and for
/// these matrix sizes the split costs more than it gains — measured 3× slower at d = 2560
/// and 15× at d = 64 on the shared 2-core machine (BENCHMARKS.md). Results are identical.
pub fn train_governor(
    train: &[ScoredDecision],
    cfg: &GovernorConfig,
    progress: bool,
) -> Result<(Governor, TrainReport), GovernorError> {
    match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
        Ok(pool) => pool.install(|| train_inner(train, cfg, progress)),
        Err(_) => train_inner(train, cfg, progress),
    }
}

fn train_inner(
    train: &[ScoredDecision],
    cfg: &GovernorConfig,
    progress: bool,
) -> Result<(Governor, TrainReport), GovernorError> {
    let t0 = Instant::now();
    check_config(cfg)?;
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
    let eps = match cfg.epsilon_90 {
        Some(e) if e.is_finite() => e,
        Some(e) => {
            return Err(GovernorError::Config {
                field: "epsilon_90",
                problem: format!("{e} is not finite"),
            })
        }
        None => epsilon_90(train)?,
    };
    let y_all = labels(train, eps);
    let (tr, va) = split_by_scene(train, cfg.val_fraction, cfg.seed)?;
    let count = |idx: &[usize]| idx.iter().filter(|&&i| y_all[i]).count();
    let (p_tr, p_va) = (count(&tr), count(&va));
    for (what, p, n) in [
        ("training split", p_tr, tr.len()),
        ("validation split", p_va, va.len()),
    ] {
        if p == 0 || p == n {
            return Err(GovernorError::OneClass {
                what: what.into(),
                positives: p,
                negatives: n - p,
            });
        }
    }
    let pos_weight = cfg
        .pos_weight
        .unwrap_or((tr.len() - p_tr) as f64 / p_tr as f64);
    let (mean, std) = fit_norm(train, &tr, d);
    let x_tr = standardised(train, &tr, &mean, &std)?;
    let x_va = standardised(train, &va, &mean, &std)?;
    let y_va: Vec<bool> = va.iter().map(|&i| y_all[i]).collect();
    let y_tr: Vec<f32> = tr.iter().map(|&i| f32::from(u8::from(y_all[i]))).collect();
    let w_tr: Vec<f32> = y_tr
        .iter()
        .map(|&y| if y > 0.5 { pos_weight as f32 } else { 1.0 })
        .collect();
    let (y_tr, w_tr) = (
        Tensor::from_slice(&y_tr, tr.len(), &Device::Cpu)?,
        Tensor::from_slice(&w_tr, tr.len(), &Device::Cpu)?,
    );

    let vars = Vars::init(d, cfg.hidden, cfg.seed)?;
    let params = ParamsAdamW {
        lr: cfg.lr,
        weight_decay: cfg.weight_decay,
        ..Default::default()
    };
    let mut opt = AdamW::new(vars.vars.clone(), params)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(1));
    let bar = crate::progress::bar(progress, cfg.epochs as u64, "governor epochs");
    let (mut best, mut best_auc, mut best_epoch) = (vars.snapshot()?, f64::NEG_INFINITY, 0);
    let mut history = Vec::new();
    let mut order: Vec<u32> = (0..tr.len() as u32).collect();
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut sum, mut batches) = (0.0f64, 0usize);
        for b in order.chunks(cfg.batch_size) {
            let idx = Tensor::from_slice(b, b.len(), &Device::Cpu)?;
            let loss = vars.loss(
                &x_tr.index_select(&idx, 0)?,
                &y_tr.index_select(&idx, 0)?,
                &w_tr.index_select(&idx, 0)?,
            )?;
            opt.backward_step(&loss)?;
            sum += f64::from(loss.to_scalar::<f32>()?);
            batches += 1;
        }
        let snap = vars.snapshot()?;
        let val_auroc = auroc(&probabilities(&snap, &x_va)?, &y_va)?;
        history.push(EpochLog {
            epoch,
            train_loss: sum / batches.max(1) as f64,
            val_auroc,
        });
        bar.set_message(format!("val AUROC {val_auroc:.4}"));
        bar.inc(1);
        if val_auroc > best_auc {
            (best, best_auc, best_epoch) = (snap, val_auroc, epoch);
        } else if epoch - best_epoch >= cfg.patience {
            break;
        }
    }
    bar.finish_and_clear();
    let report = TrainReport {
        n_train: tr.len(),
        n_val: va.len(),
        train_scenes: tr
            .iter()
            .map(|&i| train[i].scene_id.as_str())
            .collect::<BTreeSet<_>>()
            .len(),
        val_scenes: va
            .iter()
            .map(|&i| train[i].scene_id.as_str())
            .collect::<BTreeSet<_>>()
            .len(),
        train_positives: p_tr,
        val_positives: p_va,
        pos_weight,
        epsilon_90: eps,
        best_epoch,
        best_val_auroc: best_auc,
        epochs_run: history.len(),
        seconds: 0.0,
        history,
    };
    let val_scores = probabilities(&best, &x_va)?;
    let calibration = calibrate_fpr(
        &val_scores,
        &y_va,
        cfg.target_fpr,
        "validation split of the training table",
    )?;
    let mut report = report;
    report.seconds = t0.elapsed().as_secs_f64();
    let meta = GovernorMeta {
        format: meta_format(),
        d,
        hidden: cfg.hidden,
        epsilon_90: eps,
        calibration,
        config: cfg.clone(),
        training: report.clone(),
        provenance: None,
        version: env!("CARGO_PKG_VERSION").to_string(),
    };
    Ok((Governor::from_parts(meta, best, mean, std)?, report))
}

/// A randomly initialised, untrained governor of the given shape (threshold 0.5): for
/// latency benchmarks only, its scores mean nothing.
pub fn untrained_governor(d: usize, hidden: usize, seed: u64) -> Result<Governor, GovernorError> {
    if d == 0 || hidden == 0 {
        return Err(GovernorError::Config {
            field: "hidden",
            problem: "d and hidden must be ≥ 1".into(),
        });
    }
    let nan = f64::NAN;
    let calibration = Calibration {
        method: CalibrationMethod::Manual,
        threshold: 0.5,
        achieved: Rates {
            tpr: nan,
            fpr: nan,
            activation: nan,
            positives: 0,
            negatives: 0,
        },
        fpr_bound: None,
        calibration_set: "none (untrained benchmark network)".into(),
    };
    let report = TrainReport {
        n_train: 0,
        n_val: 0,
        train_scenes: 0,
        val_scenes: 0,
        train_positives: 0,
        val_positives: 0,
        pos_weight: nan,
        epsilon_90: nan,
        best_epoch: 0,
        best_val_auroc: nan,
        epochs_run: 0,
        seconds: 0.0,
        history: vec![],
    };
    let cfg = GovernorConfig {
        hidden,
        seed,
        ..Default::default()
    };
    let meta = GovernorMeta {
        format: meta_format(),
        d,
        hidden,
        epsilon_90: nan,
        calibration,
        config: cfg,
        training: report,
        provenance: Some("untrained benchmark network".into()),
        version: env!("CARGO_PKG_VERSION").to_string(),
    };
    let raw = Vars::init(d, hidden, seed)?.snapshot()?;
    Governor::from_parts(meta, raw, vec![0.0; d], vec![1.0; d])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variable_receives_a_gradient() {
        let vars = Vars::init(5, 4, 3).unwrap();
        let dev = Device::Cpu;
        let x = Tensor::from_slice(
            &[0.3f32, -1.0, 2.0, 0.5, 0.1, -0.2, 0.4, 1.5, -0.7, 0.9],
            (2, 5),
            &dev,
        )
        .unwrap();
        let y = Tensor::from_slice(&[1.0f32, 0.0], 2, &dev).unwrap();
        let w = Tensor::from_slice(&[9.0f32, 1.0], 2, &dev).unwrap();
        let loss = vars.loss(&x, &y, &w).unwrap();
        let grads = loss.backward().unwrap();
        for (i, v) in vars.vars.iter().enumerate() {
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("var {i} has no gradient"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0, "var {i} has a zero gradient");
        }
    }

    #[test]
    fn loss_equals_weighted_bce_by_hand() {
        // With all weights zero except the output bias b3 = 0 → z = 0: loss = log 2.
        let vars = Vars::init(3, 2, 0).unwrap();
        for v in &vars.vars[4..] {
            v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
        }
        let dev = Device::Cpu;
        let x = Tensor::ones((4, 3), candle_core::DType::F32, &dev).unwrap();
        let y = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0], 4, &dev).unwrap();
        let w = Tensor::from_slice(&[3.0f32, 1.0, 1.0, 3.0], 4, &dev).unwrap();
        let l = vars.loss(&x, &y, &w).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - std::f32::consts::LN_2).abs() < 1e-6, "{l}");
    }

    #[test]
    fn split_is_by_scene() {
        let rows: Vec<ScoredDecision> = (0..50)
            .map(|i| ScoredDecision {
                scene_id: format!("s{}", i / 5),
                ..Default::default()
            })
            .collect();
        let (tr, va) = split_by_scene(&rows, 0.2, 7).unwrap();
        assert_eq!(tr.len() + va.len(), 50);
        assert_eq!(va.len(), 10, "2 of 10 scenes");
        let vs: BTreeSet<&str> = va.iter().map(|&i| rows[i].scene_id.as_str()).collect();
        assert!(tr.iter().all(|&i| !vs.contains(rows[i].scene_id.as_str())));
    }
}
