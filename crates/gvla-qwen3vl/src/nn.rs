//! Small layers composed from candle primitives, computed in f32: layer norm, RMS norm and the
//! activations Hugging Face configs name.

use crate::weights::Weights;
use candle_core::{Tensor, D};
use gvla_policy::PolicyError;

/// candle errors surface as [`PolicyError::Model`].
pub fn model_err(e: candle_core::Error) -> PolicyError {
    PolicyError::Model(e.to_string())
}

pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn load(w: &Weights, prefix: &str, dim: usize) -> Result<Self, PolicyError> {
        Ok(Self {
            weight: w.get(&format!("{prefix}.weight"), &[dim])?,
            bias: w.get(&format!("{prefix}.bias"), &[dim])?,
        })
    }
}

/// `nn.LayerNorm(eps = 1e-6)` over the last dimension (biased variance).
pub fn layer_norm(x: &Tensor, n: &LayerNorm) -> candle_core::Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + 1e-6)?.sqrt()?)?
        .broadcast_mul(&n.weight)?
        .broadcast_add(&n.bias)
}

/// Qwen's RMS norm over the last dimension: `w · x / sqrt(mean(x²) + eps)`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> candle_core::Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_mul(&(ms + eps)?.sqrt()?.recip()?)?
        .broadcast_mul(weight)
}

/// The activation a config names (`hidden_act`).
pub fn act(x: &Tensor, name: &str) -> candle_core::Result<Tensor> {
    match name {
        "silu" | "swish" => x.silu(),
        "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast" => x.gelu(),
        "gelu" => x.gelu_erf(),
        "relu" => x.relu(),
        other => candle_core::bail!("activation {other:?} is not implemented"),
    }
}
