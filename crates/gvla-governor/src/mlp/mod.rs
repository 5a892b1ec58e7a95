//! The governor network f_φ (eq. 7): a 3-layer MLP d → h → h → 1 with ReLU, in two forms:
//! candle tensors for training and batch scoring, and a plain-f32 copy with the input
//! standardisation folded into the first layer for single-decision scoring on the hot path
//! ([`FlatMlp`], `flat.rs`).

mod flat;

pub(crate) use flat::FlatMlp;

use candle_core::{Tensor, D};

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
