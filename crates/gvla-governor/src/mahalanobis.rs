//! Mahalanobis-distance baseline: distance of `embedding` to the training region under a
//! Ledoit–Wolf shrinkage covariance (the estimator of `sklearn.covariance.LedoitWolf`,
//! checked against it on committed fixtures). Higher = more anomalous. As a [`Router`] it
//! is calibrated in-sample on the training region (§V-A) and saved as `router.json` +
//! `router.safetensors`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gvla_core::Progress;
use gvla_data::ScoredDecision;
use serde::{Deserialize, Serialize};

use crate::artifact::{bad, read_json, write_json, write_tensors, Tensors};
use crate::linalg::{cholesky, gram, lower_inverse_transposed, matmul_f64};
use crate::router::{check_labels, FitRouter, Router, RouterInput, RouterKind};
use crate::router::{ROUTER_META, ROUTER_WEIGHTS};
use crate::{calibrate_fpr, Calibration, GovernorError};

const FORMAT: &str = "gvla-mahalanobis/1";

/// A fitted Mahalanobis detector.
#[derive(Debug, Clone)]
pub struct Mahalanobis {
    d: usize,
    mean: Vec<f64>,
    /// Wᵀ with W = L⁻¹, Σ_shrunk = L Lᵀ (row-major d×d).
    whiten_t: Vec<f64>,
    stats: MahalanobisStats,
    calibration: Calibration,
}

/// Settings of [`FitRouter::fit`] for [`Mahalanobis`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MahalanobisConfig {
    /// FPR on the training region that α is calibrated to (§V-A: 5%).
    pub target_fpr: f64,
}

impl Default for MahalanobisConfig {
    fn default() -> Self {
        Self { target_fpr: 0.05 }
    }
}

/// Everything in a saved Mahalanobis router's `router.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Meta {
    kind: RouterKind,
    format: String,
    stats: MahalanobisStats,
    calibration: Calibration,
    /// gvla-governor version that fitted it.
    version: String,
}

/// What the fit found (reported beside the evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MahalanobisStats {
    pub n: usize,
    pub d: usize,
    /// Ledoit–Wolf shrinkage intensity in [0, 1].
    pub shrinkage: f64,
}

/// A re-readable source of embeddings: each call `pass(f)` hands `f` every row in table
/// order, in consecutive chunks (a table on disk read batch by batch, or rows in memory).
pub type EmbeddingPasses<'a> = dyn FnMut(&mut dyn FnMut(&[&[f32]]) -> Result<(), GovernorError>) -> Result<(), GovernorError>
    + 'a;

/// Rows per Gram-accumulation chunk; chunks handed in by a pass are split at multiples of
/// it, so passes whose chunks are multiples of it sum the same partial Grams.
pub const GRAM_CHUNK: usize = 2048;

impl Mahalanobis {
    /// Fits the mean and the Ledoit–Wolf shrunk covariance of `rows` (n ≥ 2); α is left
    /// above every score until calibrated ([`FitRouter::fit`] calibrates it).
    pub fn from_embeddings(rows: &[&[f32]]) -> Result<Self, GovernorError> {
        Self::from_passes(&mut |f| rows.chunks(2 * GRAM_CHUNK).try_for_each(&mut *f))
    }

    /// [`Self::from_embeddings`] of rows read in two passes (the mean, then the centred
    /// Gram matrix), so they need not be in memory at once. Where every chunk but the last
    /// is a multiple of [`GRAM_CHUNK`] rows, the result is bit for bit that of
    /// [`Self::from_embeddings`] on the same rows.
    pub fn from_passes(pass: &mut EmbeddingPasses) -> Result<Self, GovernorError> {
        let (mut mean, mut n) = (Vec::<f64>::new(), 0usize);
        pass(&mut |chunk| {
            for r in chunk {
                if n == 0 {
                    mean = vec![0.0; r.len()];
                }
                if r.len() != mean.len() {
                    return Err(GovernorError::Dimension {
                        row: n,
                        decision_id: String::new(),
                        len: r.len(),
                        expected: mean.len(),
                    });
                }
                mean.iter_mut()
                    .zip(r.iter())
                    .for_each(|(m, &x)| *m += f64::from(x));
                n += 1;
            }
            Ok(())
        })?;
        if n == 0 || mean.is_empty() {
            return Err(GovernorError::Empty {
                what: "Mahalanobis training embeddings".into(),
            });
        }
        if n < 2 {
            return Err(GovernorError::Empty {
                what: "Mahalanobis needs at least 2 training embeddings".into(),
            });
        }
        let d = mean.len();
        mean.iter_mut().for_each(|m| *m /= n as f64);
        // Centred rows go to the Gram accumulator chunk by chunk: the n×d f64 copy of the
        // data is never held at once (1 GB at n = 50 000, d = 2560).
        let mut acc = Tensor::zeros((d, d), DType::F64, &Device::Cpu)?;
        let mut sum_sq_norm2 = 0.0; // Σ_i ||x_i||⁴, the `beta_` term of Ledoit–Wolf
        pass(&mut |rows| {
            for chunk in rows.chunks(GRAM_CHUNK) {
                let mut xc = Vec::with_capacity(chunk.len() * d);
                for r in chunk {
                    let start = xc.len();
                    xc.extend(r.iter().zip(&mean).map(|(&x, m)| f64::from(x) - m));
                    let sq: f64 = xc[start..].iter().map(|v| v * v).sum();
                    sum_sq_norm2 += sq * sq;
                }
                acc = (&acc + gram(&xc, d)?)?;
            }
            Ok(())
        })?;
        let emp = (acc / n as f64)?.flatten_all()?.to_vec1::<f64>()?;
        let (cov, shrinkage) = ledoit_wolf(&emp, d, n, sum_sq_norm2);
        let l = cholesky(&cov, d).ok_or_else(|| GovernorError::Empty {
            what: "Mahalanobis: shrunk covariance is singular (all embeddings identical?)".into(),
        })?;
        Ok(Self {
            d,
            mean,
            whiten_t: lower_inverse_transposed(&l, d),
            stats: MahalanobisStats { n, d, shrinkage },
            calibration: Calibration::manual(f64::MAX, "none (not calibrated)"),
        })
    }

    /// α at `cfg.target_fpr` on the training region's own (in-sample) scores, as
    /// [`FitRouter::fit`] calibrates it.
    pub fn calibrated_in_sample(
        mut self,
        train_scores: &[f64],
        labels: &[bool],
        cfg: &MahalanobisConfig,
    ) -> Result<Self, GovernorError> {
        self.calibration = calibrate_fpr(
            train_scores,
            labels,
            cfg.target_fpr,
            "training region (in-sample)",
        )?;
        Ok(self)
    }

    pub fn stats(&self) -> MahalanobisStats {
        self.stats
    }

    /// Squared Mahalanobis distances (`sklearn ... .mahalanobis(X)`) of many rows at once.
    pub fn score_batch(&self, rows: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        let w = Tensor::from_slice(&self.whiten_t, (self.d, self.d), &Device::Cpu)?;
        let mut out = Vec::with_capacity(rows.len());
        for chunk in rows.chunks(GRAM_CHUNK) {
            let mut xc = Vec::with_capacity(chunk.len() * self.d);
            for r in chunk {
                if r.len() != self.d {
                    return Err(GovernorError::InputDim {
                        len: r.len(),
                        expected: self.d,
                    });
                }
                xc.extend(r.iter().zip(&self.mean).map(|(&x, m)| f64::from(x) - m));
            }
            let z = matmul_f64(&xc, chunk.len(), self.d, &w)?;
            out.extend(
                z.chunks(self.d)
                    .map(|zr| zr.iter().map(|v| v * v).sum::<f64>()),
            );
        }
        Ok(out)
    }

    /// Squared distance of one row, without candle (the per-decision cost online).
    pub fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        if x.len() != self.d {
            return Err(GovernorError::InputDim {
                len: x.len(),
                expected: self.d,
            });
        }
        let xc: Vec<f64> = x
            .iter()
            .zip(&self.mean)
            .map(|(&v, m)| f64::from(v) - m)
            .collect();
        // z_i = Σ_{k ≤ i} W[i][k] xc_k, with W[i][k] = whiten_t[k*d + i]: accumulate by k.
        let mut z = vec![0.0f64; self.d];
        for (k, &xk) in xc.iter().enumerate() {
            let row = &self.whiten_t[k * self.d + k..(k + 1) * self.d];
            for (zi, &w) in z[k..].iter_mut().zip(row) {
                *zi += w * xk;
            }
        }
        Ok(z.iter().map(|v| v * v).sum())
    }
}

impl FitRouter for Mahalanobis {
    type Config = MahalanobisConfig;

    /// Fits on every training embedding and calibrates α at the target FPR on the same
    /// (in-sample) scores.
    fn fit(
        train: &[ScoredDecision],
        labels: &[bool],
        cfg: &MahalanobisConfig,
        _progress: &dyn Progress,
    ) -> Result<Self, GovernorError> {
        check_labels(train, labels)?;
        let rows = RouterInput::Embedding.rows(train, None)?;
        let m = Self::from_embeddings(&rows)?;
        let train_scores = Mahalanobis::score_batch(&m, &rows)?;
        m.calibrated_in_sample(&train_scores, labels, cfg)
    }
}

impl Router for Mahalanobis {
    fn kind(&self) -> RouterKind {
        RouterKind::Mahalanobis
    }
    fn name(&self) -> String {
        format!("mahalanobis(d={}, alpha={:.4})", self.d, self.threshold())
    }
    fn input(&self) -> RouterInput {
        RouterInput::Embedding
    }
    fn dim(&self) -> usize {
        self.d
    }
    fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        Mahalanobis::score(self, x)
    }
    fn score_batch(&self, xs: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        Mahalanobis::score_batch(self, xs)
    }
    fn calibration(&self) -> &Calibration {
        &self.calibration
    }
    fn set_calibration(&mut self, calibration: Calibration) {
        self.calibration = calibration;
    }
    fn save(&self, dir: &Path) -> Result<(), GovernorError> {
        let d = self.d;
        let dev = Device::Cpu;
        let map = HashMap::from([
            ("mean".to_string(), Tensor::from_slice(&self.mean, d, &dev)?),
            (
                "whiten_t".to_string(),
                Tensor::from_slice(&self.whiten_t, (d, d), &dev)?,
            ),
        ]);
        write_tensors(&dir.join(ROUTER_WEIGHTS), &map)?;
        let meta = Meta {
            kind: RouterKind::Mahalanobis,
            format: FORMAT.into(),
            stats: self.stats,
            calibration: self.calibration.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
        };
        write_json(&dir.join(ROUTER_META), &meta)
    }
}

impl Mahalanobis {
    /// Loads a detector saved by [`Router::save`], checking its kind, format and shapes.
    pub fn load(dir: &Path) -> Result<Self, GovernorError> {
        let mpath = dir.join(ROUTER_META);
        let meta: Meta = read_json(&mpath)?;
        if meta.kind != RouterKind::Mahalanobis || meta.format != FORMAT {
            return Err(bad(
                &mpath,
                format!(
                    "a {:?} router of format `{}`, expected `{FORMAT}`",
                    meta.kind, meta.format
                ),
            ));
        }
        let d = meta.stats.d;
        let w = Tensors::read(&dir.join(ROUTER_WEIGHTS))?;
        Ok(Self {
            d,
            mean: w.f64s("mean", &[d])?,
            whiten_t: w.f64s("whiten_t", &[d, d])?,
            stats: meta.stats,
            calibration: meta.calibration,
        })
    }
}

/// The Ledoit–Wolf shrunk covariance (1−s)·S + s·μ·I and the intensity s, exactly as
/// `sklearn.covariance.ledoit_wolf_shrinkage` computes them from the centred data.
fn ledoit_wolf(emp: &[f64], d: usize, n: usize, sum_sq_norm2: f64) -> (Vec<f64>, f64) {
    let (nf, df) = (n as f64, d as f64);
    let trace: f64 = (0..d).map(|i| emp[i * d + i]).sum();
    let mu = trace / df;
    let delta_ = emp.iter().map(|v| v * v).sum::<f64>();
    let beta = (sum_sq_norm2 / nf - delta_) / (df * nf);
    let delta = (delta_ - 2.0 * mu * trace + df * mu * mu) / df;
    let beta = beta.min(delta);
    let s = if beta == 0.0 { 0.0 } else { beta / delta };
    let mut cov: Vec<f64> = emp.iter().map(|v| (1.0 - s) * v).collect();
    for i in 0..d {
        cov[i * d + i] += s * mu;
    }
    (cov, s)
}
