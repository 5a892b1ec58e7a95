//! The attention alone as a candle op on packed rows, for the tests: the network runs the
//! attention inside `ops::attention_residual` (the first half of a block as one op), and
//! these tests pin the kernels' values and gradients against candle's composed attention
//! and their bits against earlier kernels through this op.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

use super::{backward_rows, forward_rows, Dims};
use crate::model::ops::contiguous_f32;

impl Dims {
    /// The shape of rows `[B·T, 3d]` of sequences of `t` tokens.
    pub(super) fn of(l: &Layout, heads: usize, t: usize, op: &str) -> Result<Self> {
        let (rows, three_d) = l.shape().dims2()?;
        Self::of_rows(rows, three_d, heads, t, op)
    }
}

/// Causal self-attention over the rows of `qkv [B·T, 3·d]` (sequences of `seq` tokens
/// one after another) with `heads` heads, giving `y [B·T, d]`, differentiable.
///
/// Rows, not `[B, T, 3d]`: the training forward keeps its activations as 2-D rows
/// (`MicroVlaNet::run`), because every reshape is a node of candle's graph whose backward
/// allocates a zero-filled gradient and adds into it (BENCHMARKS.md, session 18).
pub(crate) fn causal_attention(qkv: &Tensor, seq: usize, heads: usize) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(CausalAttention {
        heads,
        seq,
        blocked: true,
    })
}

pub(super) struct CausalAttention {
    pub(super) heads: usize,
    /// Tokens per sequence of the rows.
    pub(super) seq: usize,
    /// Query rows in blocks (`kernel`); false only in the test of the blocks' bits.
    pub(super) blocked: bool,
}

impl CustomOp1 for CausalAttention {
    fn name(&self) -> &'static str {
        "gvla-causal-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let dm = Dims::of(l, self.heads, self.seq, self.name())?;
        let y = forward_rows(x, dm, self.blocked);
        Ok((CpuStorage::F32(y), Shape::from((dm.b * dm.t, dm.d))))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(arg.apply_op3_no_bwd(
            res,
            &g,
            &CausalAttentionBwd {
                heads: self.heads,
                seq: self.seq,
                blocked: self.blocked,
            },
        )?))
    }
}

/// The gradient of [`CausalAttention`] with respect to its packed input.
pub(super) struct CausalAttentionBwd {
    pub(super) heads: usize,
    pub(super) seq: usize,
    pub(super) blocked: bool,
}

impl CustomOp3 for CausalAttentionBwd {
    fn name(&self) -> &'static str {
        "gvla-causal-attention-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, self.name())?;
        let y = contiguous_f32(s2, l2, self.name())?;
        let g = contiguous_f32(s3, l3, self.name())?;
        let dm = Dims::of(l1, self.heads, self.seq, self.name())?;
        let dx = backward_rows(x, y, g, dm, self.blocked, self.name())?;
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}
