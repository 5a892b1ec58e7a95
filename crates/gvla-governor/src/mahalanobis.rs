//! Mahalanobis-distance baseline: distance of `embedding` to the training region under a
//! Ledoit–Wolf shrinkage covariance (the estimator of `sklearn.covariance.LedoitWolf`,
//! checked against it on committed fixtures). Higher = more anomalous.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::linalg::{cholesky, gram, lower_inverse_transposed, matmul_f64};
use crate::GovernorError;

/// A fitted Mahalanobis detector.
#[derive(Debug, Clone)]
pub struct Mahalanobis {
    d: usize,
    mean: Vec<f64>,
    /// Wᵀ with W = L⁻¹, Σ_shrunk = L Lᵀ (row-major d×d).
    whiten_t: Vec<f64>,
    stats: MahalanobisStats,
}

/// What the fit found (reported beside the evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MahalanobisStats {
    pub n: usize,
    pub d: usize,
    /// Ledoit–Wolf shrinkage intensity in [0, 1].
    pub shrinkage: f64,
}

fn check_rows(rows: &[&[f32]]) -> Result<usize, GovernorError> {
    let d = rows
        .first()
        .map(|r| r.len())
        .ok_or_else(|| GovernorError::Empty {
            what: "Mahalanobis training embeddings".into(),
        })?;
    if let Some((row, r)) = rows.iter().enumerate().find(|(_, r)| r.len() != d) {
        return Err(GovernorError::Dimension {
            row,
            decision_id: String::new(),
            len: r.len(),
            expected: d,
        });
    }
    Ok(d)
}

impl Mahalanobis {
    /// Fits the mean and the Ledoit–Wolf shrunk covariance of `rows` (n ≥ 2).
    pub fn fit(rows: &[&[f32]]) -> Result<Self, GovernorError> {
        let d = check_rows(rows)?;
        let n = rows.len();
        if n < 2 {
            return Err(GovernorError::Empty {
                what: "Mahalanobis needs at least 2 training embeddings".into(),
            });
        }
        let mut mean = vec![0.0f64; d];
        for r in rows {
            for (m, &x) in mean.iter_mut().zip(r.iter()) {
                *m += f64::from(x);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        // Centred rows go to the Gram accumulator chunk by chunk: the n×d f64 copy of the
        // data is never held at once (1 GB at n = 50 000, d = 2560).
        let mut acc = Tensor::zeros((d, d), DType::F64, &Device::Cpu)?;
        let mut sum_sq_norm2 = 0.0; // Σ_i ||x_i||⁴, the `beta_` term of Ledoit–Wolf
        for chunk in rows.chunks(2048) {
            let mut xc = Vec::with_capacity(chunk.len() * d);
            for r in chunk {
                let start = xc.len();
                xc.extend(r.iter().zip(&mean).map(|(&x, m)| f64::from(x) - m));
                let sq: f64 = xc[start..].iter().map(|v| v * v).sum();
                sum_sq_norm2 += sq * sq;
            }
            acc = (acc + gram(&xc, d)?)?;
        }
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
        })
    }

    pub fn stats(&self) -> MahalanobisStats {
        self.stats
    }

    /// Squared Mahalanobis distances (`sklearn ... .mahalanobis(X)`) of many rows at once.
    pub fn score_batch(&self, rows: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        let w = Tensor::from_slice(&self.whiten_t, (self.d, self.d), &Device::Cpu)?;
        let mut out = Vec::with_capacity(rows.len());
        for chunk in rows.chunks(2048) {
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
