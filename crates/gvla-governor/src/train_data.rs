//! The governor's training data: the scene-level validation split, the input
//! standardisation fitted on the training split, and the per-row targets and loss weights.

use std::collections::BTreeSet;

use candle_core::{Device, Tensor};
use gvla_data::ScoredDecision;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::governor::GovernorConfig;
use crate::GovernorError;

/// Scene-level split by a seeded shuffle of the sorted scene ids: the first
/// round(frac · n_scenes) (at least 1, at most all but 1) are held out. Returns
/// (train indices, validation indices). Deliberately not `gvla_data::split_by_scene` (a
/// per-scene hash, so only about `frac` of the scenes): this one holds out an exact number
/// of scenes, and every saved governor was trained on it.
pub(crate) fn split_scenes_shuffled(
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

/// Per-feature mean and standard deviation (population, floor 1e-6 → 1 for constants),
/// accumulated in two passes over the training rows in table order: one home for the
/// in-memory fit ([`fit_norm`]) and the streamed one (`train_stream`), which add the same
/// numbers in the same order and so give the same bits.
pub(crate) struct Moments {
    m: Vec<f64>,
    s2: Vec<f64>,
}

impl Moments {
    pub fn new(d: usize) -> Self {
        Self {
            m: vec![0.0; d],
            s2: vec![0.0; d],
        }
    }

    /// First pass: one training row into the sum.
    pub fn add_to_mean(&mut self, x: &[f32]) {
        for (m, &v) in self.m.iter_mut().zip(x) {
            *m += f64::from(v);
        }
    }

    /// Between the passes: the sum of `n` rows becomes their mean.
    pub fn divide_mean(&mut self, n: usize) {
        let n = n.max(1) as f64;
        self.m.iter_mut().for_each(|v| *v /= n);
    }

    /// Second pass: one training row into the sum of squared deviations.
    pub fn add_to_var(&mut self, x: &[f32]) {
        for ((s, &v), m) in self.s2.iter_mut().zip(x).zip(&self.m) {
            *s += (f64::from(v) - m).powi(2);
        }
    }

    /// (mean, std) of the `n` rows, as f32.
    pub fn finish(&self, n: usize) -> (Vec<f32>, Vec<f32>) {
        let n = n.max(1) as f64;
        let std = self
            .s2
            .iter()
            .map(|v| (v / n).sqrt())
            .map(|s| if s > 1e-6 { s } else { 1.0 });
        (
            self.m.iter().map(|&v| v as f32).collect(),
            std.map(|v| v as f32).collect(),
        )
    }
}

fn fit_norm(rows: &[ScoredDecision], idx: &[usize], d: usize) -> (Vec<f32>, Vec<f32>) {
    let mut mo = Moments::new(d);
    idx.iter().for_each(|&i| mo.add_to_mean(&rows[i].embedding));
    mo.divide_mean(idx.len());
    idx.iter().for_each(|&i| mo.add_to_var(&rows[i].embedding));
    mo.finish(idx.len())
}

/// Appends `(x - mean) / std` to `out` (the network's input).
pub(crate) fn standardise_into(out: &mut Vec<f32>, x: &[f32], mean: &[f32], std: &[f32]) {
    out.extend(
        x.iter()
            .zip(mean.iter().zip(std))
            .map(|(v, (m, s))| (v - m) / s),
    );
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
        standardise_into(&mut x, &rows[i].embedding, mean, std);
    }
    Ok(Tensor::from_slice(&x, (idx.len(), d), &Device::Cpu)?)
}

/// The loss weight of a row with label `y` (positives weighted by `pos_weight`).
pub(crate) fn loss_weight(y: bool, pos_weight: f64) -> f32 {
    if y {
        pos_weight as f32
    } else {
        1.0
    }
}

/// The positive weight of eq.-10 BCE: configured, else negatives / positives of the
/// training split.
pub(crate) fn pos_weight(cfg: &GovernorConfig, split: &Split) -> f64 {
    cfg.pos_weight
        .unwrap_or((split.tr.len() - split.p_tr) as f64 / split.p_tr as f64)
}

/// The scene-level split and its positives; both sides must hold both classes.
pub(crate) struct Split {
    pub tr: Vec<usize>,
    pub va: Vec<usize>,
    pub p_tr: usize,
    pub p_va: usize,
}

impl Split {
    pub fn new(
        train: &[ScoredDecision],
        y: &[bool],
        cfg: &GovernorConfig,
    ) -> Result<Self, GovernorError> {
        let (tr, va) = split_scenes_shuffled(train, cfg.val_fraction, cfg.seed)?;
        let count = |idx: &[usize]| idx.iter().filter(|&&i| y[i]).count();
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
        Ok(Self { tr, va, p_tr, p_va })
    }

    pub fn scenes(train: &[ScoredDecision], idx: &[usize]) -> usize {
        idx.iter()
            .map(|&i| train[i].scene_id.as_str())
            .collect::<BTreeSet<_>>()
            .len()
    }
}

/// Standardised inputs, targets and loss weights of both splits.
pub(crate) struct TrainData {
    pub n_tr: usize,
    pub pos_weight: f64,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub x_tr: Tensor,
    pub y_tr: Tensor,
    pub w_tr: Tensor,
    pub x_va: Tensor,
    pub y_va: Vec<bool>,
}

impl TrainData {
    pub fn new(
        train: &[ScoredDecision],
        y: &[bool],
        split: &Split,
        cfg: &GovernorConfig,
        d: usize,
    ) -> Result<Self, GovernorError> {
        let (tr, va) = (&split.tr, &split.va);
        let pos_weight = pos_weight(cfg, split);
        let (mean, std) = fit_norm(train, tr, d);
        let x_tr = standardised(train, tr, &mean, &std)?;
        let x_va = standardised(train, va, &mean, &std)?;
        let y_va: Vec<bool> = va.iter().map(|&i| y[i]).collect();
        let y_tr: Vec<f32> = tr.iter().map(|&i| f32::from(u8::from(y[i]))).collect();
        let w_tr: Vec<f32> = tr.iter().map(|&i| loss_weight(y[i], pos_weight)).collect();
        Ok(Self {
            n_tr: tr.len(),
            pos_weight,
            mean,
            std,
            x_tr,
            y_tr: Tensor::from_slice(&y_tr, tr.len(), &Device::Cpu)?,
            w_tr: Tensor::from_slice(&w_tr, tr.len(), &Device::Cpu)?,
            x_va,
            y_va,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_by_scene() {
        let rows: Vec<ScoredDecision> = (0..50)
            .map(|i| ScoredDecision {
                scene_id: format!("s{}", i / 5),
                ..Default::default()
            })
            .collect();
        let (tr, va) = split_scenes_shuffled(&rows, 0.2, 7).unwrap();
        assert_eq!(tr.len() + va.len(), 50);
        assert_eq!(va.len(), 10, "2 of 10 scenes");
        let vs: BTreeSet<&str> = va.iter().map(|&i| rows[i].scene_id.as_str()).collect();
        assert!(tr.iter().all(|&i| !vs.contains(rows[i].scene_id.as_str())));
    }
}
