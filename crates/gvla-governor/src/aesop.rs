//! AESOP-style baseline (Sinha et al.): a decision is anomalous when its embedding is far,
//! in cosine similarity, from the nominal experience seen in training. Score = 1 − mean
//! cosine similarity to the k most similar embeddings of the nominal memory bank.
//! Higher = more anomalous. As a [`Router`] its bank is the nominal training decisions and
//! α is calibrated leave-one-scene-out on the training region (§V-A); it reads the
//! embedding or the scene embedding, and is saved as `router.json` + `router.safetensors`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use gvla_core::Progress;
use gvla_data::ScoredDecision;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::artifact::{bad, read_json, write_json, write_tensors, Tensors};
use crate::linalg::matmul_f32;
use crate::router::{check_labels, FitRouter, Router, RouterInput, RouterKind};
use crate::router::{ROUTER_META, ROUTER_WEIGHTS};
use crate::{calibrate_fpr, Calibration, GovernorError};

const FORMAT: &str = "gvla-aesop/1";

/// A fitted nearest-neighbour memory bank of unit-normalised nominal embeddings.
#[derive(Debug, Clone)]
pub struct Aesop {
    d: usize,
    k: usize,
    m: usize,
    /// m×d, row-major, unit rows (zero rows stay zero: similarity 0 to everything).
    bank: Vec<f32>,
    input: RouterInput,
    calibration: Calibration,
}

/// Settings of [`FitRouter::fit`] for [`Aesop`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AesopConfig {
    /// Number of nearest nominal neighbours averaged.
    pub k: usize,
    /// At most this many nominal training decisions in the bank (a seeded subsample beyond
    /// it: exact kNN costs n_queries × bank × d).
    pub bank_size: usize,
    /// Seed of that subsample.
    pub seed: u64,
    /// FPR on the training region that α is calibrated to (§V-A: 5%).
    pub target_fpr: f64,
    /// What the bank and the queries are made of.
    pub input: RouterInput,
}

impl Default for AesopConfig {
    fn default() -> Self {
        Self {
            k: 5,
            bank_size: 10_000,
            // `EvalConfig`'s default seed 0, offset as the evaluation offsets it.
            seed: 17,
            target_fpr: 0.05,
            input: RouterInput::Embedding,
        }
    }
}

/// Everything in a saved AESOP router's `router.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Meta {
    kind: RouterKind,
    format: String,
    input: RouterInput,
    d: usize,
    k: usize,
    bank_size: usize,
    calibration: Calibration,
    /// gvla-governor version that fitted it.
    version: String,
}

fn normalise(x: &[f32]) -> Vec<f32> {
    let n = x.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > 0.0 {
        x.iter().map(|v| v / n).collect()
    } else {
        x.to_vec()
    }
}

/// Mean of the `k` largest values of `sims`, skipping the indices where `skip(j)`.
fn top_k_mean(sims: &[f32], k: usize, skip: impl Fn(usize) -> bool) -> f64 {
    let mut top: Vec<f32> = Vec::with_capacity(k + 1);
    for (j, &s) in sims.iter().enumerate() {
        if skip(j) {
            continue;
        }
        if top.len() < k {
            top.push(s);
            top.sort_by(|a, b| b.total_cmp(a));
        } else if top.last().is_some_and(|&last| s > last) {
            top.pop();
            let pos = top.partition_point(|&t| t >= s);
            top.insert(pos, s);
        }
    }
    top.iter().map(|&v| f64::from(v)).sum::<f64>() / top.len().max(1) as f64
}

impl Aesop {
    /// A bank of the nominal embeddings `nominal` (all one length), k nearest neighbours,
    /// read as `embedding`; α is left above every score until calibrated.
    pub fn from_bank(nominal: &[&[f32]], k: usize) -> Result<Self, GovernorError> {
        let d = nominal
            .first()
            .map(|r| r.len())
            .ok_or_else(|| GovernorError::Empty {
                what: "AESOP nominal memory bank".into(),
            })?;
        if k == 0 || k >= nominal.len() {
            return Err(GovernorError::Config {
                field: "aesop_k",
                problem: format!("k = {k} must be in 1..{} (bank size)", nominal.len()),
            });
        }
        let mut bank = Vec::with_capacity(nominal.len() * d);
        for (row, r) in nominal.iter().enumerate() {
            if r.len() != d {
                return Err(GovernorError::Dimension {
                    row,
                    decision_id: String::new(),
                    len: r.len(),
                    expected: d,
                });
            }
            bank.extend(normalise(r));
        }
        Ok(Self {
            d,
            k,
            m: nominal.len(),
            bank,
            input: RouterInput::Embedding,
            calibration: Calibration::manual(f64::MAX, "none (not calibrated)"),
        })
    }

    pub fn bank_size(&self) -> usize {
        self.m
    }

    /// Scores many queries. With `groups = Some((bank_groups, query_groups))`, bank entries
    /// of the query's own group are skipped: leave-one-scene-out scoring of training
    /// decisions, whose scene neighbours are near duplicates of themselves.
    pub fn score_batch_grouped(
        &self,
        queries: &[&[f32]],
        groups: Option<(&[u32], &[u32])>,
    ) -> Result<Vec<f64>, GovernorError> {
        if let Some((b, q)) = groups {
            if b.len() != self.m || q.len() != queries.len() {
                return Err(GovernorError::Length {
                    scores: q.len(),
                    labels: queries.len(),
                });
            }
        }
        let bank_t = Tensor::from_slice(&self.bank, (self.m, self.d), &Device::Cpu)?
            .t()?
            .contiguous()?;
        let mut out = Vec::with_capacity(queries.len());
        let chunk = 512;
        for (c, qs) in queries.chunks(chunk).enumerate() {
            let mut q = Vec::with_capacity(qs.len() * self.d);
            for r in qs {
                if r.len() != self.d {
                    return Err(GovernorError::InputDim {
                        len: r.len(),
                        expected: self.d,
                    });
                }
                q.extend(normalise(r));
            }
            let sims = matmul_f32(&q, qs.len(), self.d, &bank_t)?;
            for (i, row) in sims.chunks(self.m).enumerate() {
                let qi = c * chunk + i;
                let skip = |j: usize| groups.is_some_and(|(b, q)| b[j] == q[qi]);
                out.push(1.0 - top_k_mean(row, self.k, skip));
            }
        }
        Ok(out)
    }

    /// Score of one query without candle (the per-decision cost online).
    pub fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        if x.len() != self.d {
            return Err(GovernorError::InputDim {
                len: x.len(),
                expected: self.d,
            });
        }
        let q = normalise(x);
        let sims: Vec<f32> = self
            .bank
            .chunks(self.d)
            .map(|b| b.iter().zip(&q).map(|(a, c)| a * c).sum())
            .collect();
        Ok(1.0 - top_k_mean(&sims, self.k, |_| false))
    }
}

/// Scene ids as small integers, numbered in order of first appearance.
fn scene_groups(rows: &[ScoredDecision]) -> Vec<u32> {
    let mut ids: HashMap<&str, u32> = HashMap::new();
    rows.iter()
        .map(|r| {
            let next = ids.len() as u32;
            *ids.entry(r.scene_id.as_str()).or_insert(next)
        })
        .collect()
}

impl FitRouter for Aesop {
    type Config = AesopConfig;

    /// The bank is the nominal (y = 0) training decisions, subsampled to `bank_size`; α is
    /// calibrated at the target FPR on leave-one-scene-out training scores: decisions of one
    /// scene are near duplicates, so in-sample neighbours would make every score nominal.
    fn fit(
        train: &[ScoredDecision],
        labels: &[bool],
        cfg: &AesopConfig,
        _progress: &dyn Progress,
    ) -> Result<Self, GovernorError> {
        check_labels(train, labels)?;
        let xs = cfg.input.rows(train, None)?;
        let mut nominal: Vec<usize> = (0..train.len()).filter(|&i| !labels[i]).collect();
        if nominal.len() > cfg.bank_size {
            nominal.shuffle(&mut ChaCha8Rng::seed_from_u64(cfg.seed));
            nominal.truncate(cfg.bank_size);
            nominal.sort_unstable();
        }
        let bank: Vec<&[f32]> = nominal.iter().map(|&i| xs[i]).collect();
        let mut a = Self::from_bank(&bank, cfg.k)?;
        a.input = cfg.input;
        let group = scene_groups(train);
        let bank_groups: Vec<u32> = nominal.iter().map(|&i| group[i]).collect();
        let train_scores = a.score_batch_grouped(&xs, Some((&bank_groups, &group)))?;
        a.calibration = calibrate_fpr(
            &train_scores,
            labels,
            cfg.target_fpr,
            "training region (leave-one-scene-out)",
        )?;
        Ok(a)
    }
}

impl Router for Aesop {
    fn kind(&self) -> RouterKind {
        RouterKind::Aesop
    }
    fn name(&self) -> String {
        format!(
            "aesop({}, d={}, k={}, bank={}, alpha={:.4})",
            self.input.as_str(),
            self.d,
            self.k,
            self.m,
            self.threshold()
        )
    }
    fn input(&self) -> RouterInput {
        self.input
    }
    fn dim(&self) -> usize {
        self.d
    }
    fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        Aesop::score(self, x)
    }
    fn score_batch(&self, xs: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        self.score_batch_grouped(xs, None)
    }
    fn calibration(&self) -> &Calibration {
        &self.calibration
    }
    fn set_calibration(&mut self, calibration: Calibration) {
        self.calibration = calibration;
    }
    fn save(&self, dir: &Path) -> Result<(), GovernorError> {
        let bank = Tensor::from_slice(&self.bank, (self.m, self.d), &Device::Cpu)?;
        write_tensors(
            &dir.join(ROUTER_WEIGHTS),
            &HashMap::from([("bank".to_string(), bank)]),
        )?;
        let meta = Meta {
            kind: RouterKind::Aesop,
            format: FORMAT.into(),
            input: self.input,
            d: self.d,
            k: self.k,
            bank_size: self.m,
            calibration: self.calibration.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
        };
        write_json(&dir.join(ROUTER_META), &meta)
    }
}

impl Aesop {
    /// Loads a detector saved by [`Router::save`], checking its kind, format and shapes.
    pub fn load(dir: &Path) -> Result<Self, GovernorError> {
        let mpath = dir.join(ROUTER_META);
        let meta: Meta = read_json(&mpath)?;
        if meta.kind != RouterKind::Aesop || meta.format != FORMAT {
            return Err(bad(
                &mpath,
                format!(
                    "a {:?} router of format `{}`, expected `{FORMAT}`",
                    meta.kind, meta.format
                ),
            ));
        }
        if meta.k == 0 || meta.k >= meta.bank_size {
            return Err(bad(
                &mpath,
                format!("k = {} with a bank of {}", meta.k, meta.bank_size),
            ));
        }
        let w = Tensors::read(&dir.join(ROUTER_WEIGHTS))?;
        Ok(Self {
            d: meta.d,
            k: meta.k,
            m: meta.bank_size,
            bank: w.f32s("bank", &[meta.bank_size, meta.d])?,
            input: meta.input,
            calibration: meta.calibration,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_and_leave_one_out_by_hand() {
        assert!((top_k_mean(&[0.1, 0.9, 0.5, 0.7], 2, |_| false) - 0.8).abs() < 1e-6);
        assert!((top_k_mean(&[0.1, 0.9, 0.5, 0.7], 2, |j| j == 1) - 0.6).abs() < 1e-6);
        let bank: Vec<Vec<f32>> = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, 1.0]];
        let refs: Vec<&[f32]> = bank.iter().map(|v| v.as_slice()).collect();
        let a = Aesop::from_bank(&refs, 1).unwrap();
        // Query along x: nearest is [1, 0] with similarity 1 → score 0; scaled copies equal.
        assert!(a.score(&[3.0, 0.0]).unwrap().abs() < 1e-6);
        let b = a
            .score_batch_grouped(&[&[3.0, 0.0]], Some((&[7, 8, 9], &[7])))
            .unwrap();
        // Without itself, the nearest is [1,1]/√2: similarity 1/√2.
        assert!((b[0] - (1.0 - 0.5f64.sqrt())).abs() < 1e-6);
    }
}
