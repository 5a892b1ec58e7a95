//! The governor network f_φ (eq. 7): a 3-layer MLP d → h → h → 1 with ReLU, in two forms:
//! candle tensors for training and batch scoring, and a plain-f32 copy with the input
//! standardisation folded into the first layer for single-decision scoring on the hot path.

use candle_core::{Device, Tensor, D};

use crate::GovernorError;

/// Weights in PyTorch `nn.Linear` layout: `fc1.weight` h×d, `fc1.bias` h, … `fc3.weight` 1×h.
#[derive(Debug, Clone)]
pub(crate) struct MlpTensors {
    pub w1: Tensor,
    pub b1: Tensor,
    pub w2: Tensor,
    pub b2: Tensor,
    pub w3: Tensor,
    pub b3: Tensor,
}

impl MlpTensors {
    /// Logits of standardised inputs `x` (n×d) → n.
    pub fn logits(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h1 = x.matmul(&self.w1.t()?)?.broadcast_add(&self.b1)?.relu()?;
        let h2 = h1.matmul(&self.w2.t()?)?.broadcast_add(&self.b2)?.relu()?;
        h2.matmul(&self.w3.t()?)?
            .broadcast_add(&self.b3)?
            .squeeze(D::Minus1)
    }
}

/// Numerically stable logistic function.
pub(crate) fn sigmoid(z: f32) -> f32 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// An ensemble's probability: its members' probabilities added in member order from 0 and
/// divided by their count — one rule for scoring and for the training's validation scores
/// (one network: its own probability, bit for bit).
pub(crate) fn mean_probability(p: &[f32]) -> f32 {
    p.iter().fold(0.0f32, |s, &x| s + x) / p.len().max(1) as f32
}

/// Row by row, [`mean_probability`] of the members' probabilities `per_member[k][i]` (every
/// member the same row count).
pub(crate) fn mean_probabilities(per_member: &[Vec<f32>]) -> Vec<f32> {
    let n = per_member.first().map_or(0, Vec::len);
    let mut p = vec![0.0f32; per_member.len()];
    (0..n)
        .map(|i| {
            for (slot, m) in p.iter_mut().zip(per_member) {
                *slot = m[i];
            }
            mean_probability(&p)
        })
        .collect()
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent lanes so the loop vectorises (AVX/AVX-512).
    let mut s = [0.0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for i in 0..8 {
            s[i] += x[i] * y[i];
        }
    }
    s.iter().sum::<f32>() + tail
}

/// Plain row-major f32 weights; `w1`/`b1` already include the input standardisation.
#[derive(Debug, Clone)]
pub(crate) struct FlatMlp {
    pub d: usize,
    pub h: usize,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    w3: Vec<f32>,
    b3: f32,
}

fn v(t: &Tensor) -> Result<Vec<f32>, GovernorError> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

impl FlatMlp {
    /// Folds z = (x − μ)/σ into fc1: W1' = W1 / σ (per column), b1' = b1 − W1' μ.
    pub fn fold(t: &MlpTensors, mean: &[f32], std: &[f32]) -> Result<Self, GovernorError> {
        let (h, d) = t.w1.dims2()?;
        let (w1, b1) = (v(&t.w1)?, v(&t.b1)?);
        let mut w1f = vec![0.0f32; h * d];
        let mut b1f = vec![0.0f32; h];
        for i in 0..h {
            let mut shift = 0.0f64;
            for j in 0..d {
                let w = w1[i * d + j] / std[j];
                w1f[i * d + j] = w;
                shift += f64::from(w) * f64::from(mean[j]);
            }
            b1f[i] = (f64::from(b1[i]) - shift) as f32;
        }
        Ok(Self {
            d,
            h,
            w1: w1f,
            b1: b1f,
            w2: v(&t.w2)?,
            b2: v(&t.b2)?,
            w3: v(&t.w3)?,
            b3: v(&t.b3)?.first().copied().unwrap_or(0.0),
        })
    }

    /// The logit f_φ(x) of one raw (unstandardised) embedding.
    pub fn logit(&self, x: &[f32]) -> Result<f32, GovernorError> {
        if x.len() != self.d {
            return Err(GovernorError::InputDim {
                len: x.len(),
                expected: self.d,
            });
        }
        let h1: Vec<f32> = (0..self.h)
            .map(|i| (dot(&self.w1[i * self.d..(i + 1) * self.d], x) + self.b1[i]).max(0.0))
            .collect();
        let h2: Vec<f32> = (0..self.h)
            .map(|i| (dot(&self.w2[i * self.h..(i + 1) * self.h], &h1) + self.b2[i]).max(0.0))
            .collect();
        Ok(dot(&self.w3, &h2) + self.b3)
    }

    /// Folded weights as candle tensors, for batch scoring of raw embeddings.
    pub fn tensors(&self) -> Result<MlpTensors, GovernorError> {
        let dev = Device::Cpu;
        Ok(MlpTensors {
            w1: Tensor::from_slice(&self.w1, (self.h, self.d), &dev)?,
            b1: Tensor::from_slice(&self.b1, self.h, &dev)?,
            w2: Tensor::from_slice(&self.w2, (self.h, self.h), &dev)?,
            b2: Tensor::from_slice(&self.b2, self.h, &dev)?,
            w3: Tensor::from_slice(&self.w3, (1, self.h), &dev)?,
            b3: Tensor::from_slice(&[self.b3], 1, &dev)?,
        })
    }
}
