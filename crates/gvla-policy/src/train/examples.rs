//! Training examples: a decision's preprocessed context plus its token sequence under
//! l_b (waypoints only) or l_s (chain of thought, ACT, waypoints), and batching.

use crate::api::PolicyError;
use crate::inputs::{batch_tensors, prepare, Prepared};
use crate::model::net::ModelConfig;
use crate::model::positions::token_positions;
use crate::tokens::codebook::Codebook;
use crate::tokens::tokenizer::{Tokenizer, ACT, FAST, PAD, SLOW};
use candle_core::{DType, Device, Tensor};
use gvla_core::{Context, Horizons};
use gvla_data::Decision;
use rayon::prelude::*;

/// One sequence to learn: `tokens` are fed after the prompt prefix, `targets[i]` is the
/// token that must follow `tokens[..=i]`.
#[derive(Debug, Clone)]
pub struct Example {
    pub item: usize,
    pub tokens: Vec<u32>,
    pub targets: Vec<u32>,
    pub weights: Vec<f32>,
}

/// A decision's checked context ([`Decision::context`], the one decoder), as a policy error.
pub fn decision_context(d: &Decision, horizons: &Horizons) -> Result<Context, PolicyError> {
    d.context(horizons)
        .map_err(|e| PolicyError::Input(e.to_string()))
}

/// Preprocesses decisions in parallel (PNG decode, resize, patchify).
pub fn prepare_decisions(
    decisions: &[Decision],
    cfg: &ModelConfig,
    horizons: &Horizons,
) -> Result<Vec<Prepared>, PolicyError> {
    decisions
        .par_iter()
        .map(|d| {
            if d.future.len() != horizons.future_steps {
                return Err(PolicyError::Input(format!(
                    "decision {}: future has {} waypoints, expected {}",
                    d.id,
                    d.future.len(),
                    horizons.future_steps
                )));
            }
            let ctx = decision_context(d, horizons)?;
            Ok(prepare(ctx.image(), ctx.history(), cfg))
        })
        .collect()
}

pub fn fast_example(item: usize, d: &Decision, tok: &Tokenizer, book: &Codebook) -> Example {
    let acts: Vec<u32> = book
        .encode(&d.history, &d.future)
        .into_iter()
        .map(|c| tok.action_token(c))
        .collect();
    let mut tokens = vec![FAST];
    tokens.extend_from_slice(&acts[..acts.len().saturating_sub(1)]);
    let weights = vec![1.0; acts.len()];
    Example {
        item,
        tokens,
        targets: acts,
        weights,
    }
}

/// An l_s example: the chain of thought as word tokens (the labeller's text encoded, or a
/// rollout's own thought in `train::self_train`, which needs no round trip through text),
/// `ACT`, then the expert's waypoint codes; the thought's tokens weigh `cot_weight`.
pub fn slow_example(
    item: usize,
    d: &Decision,
    words: &[u32],
    tok: &Tokenizer,
    book: &Codebook,
    cot_weight: f32,
) -> Example {
    let acts: Vec<u32> = book
        .encode(&d.history, &d.future)
        .into_iter()
        .map(|c| tok.action_token(c))
        .collect();
    let mut tokens = vec![SLOW];
    tokens.extend_from_slice(words);
    tokens.push(ACT);
    tokens.extend_from_slice(&acts[..acts.len().saturating_sub(1)]);
    let mut targets = words.to_vec();
    targets.push(ACT);
    targets.extend_from_slice(&acts);
    let mut weights = vec![cot_weight; words.len() + 1];
    weights.extend(std::iter::repeat_n(1.0, acts.len()));
    Example {
        item,
        tokens,
        targets,
        weights,
    }
}

/// Batch tensors: patches, history, tokens and their positions `[B, L]`, flat targets and
/// weights `[B·L]`.
pub struct Batch {
    pub patches: Tensor,
    pub history: Tensor,
    pub tokens: Tensor,
    pub positions: Tensor,
    pub targets: Tensor,
    pub weights: Tensor,
}

pub fn make_batch(
    examples: &[&Example],
    items: &[Prepared],
    cfg: &ModelConfig,
    tok: &Tokenizer,
) -> candle_core::Result<Batch> {
    let dev = Device::Cpu;
    let len = examples.iter().map(|e| e.tokens.len()).max().unwrap_or(1);
    let b = examples.len();
    let mut toks = Vec::with_capacity(b * len);
    let mut tgts = Vec::with_capacity(b * len);
    let mut ws = Vec::with_capacity(b * len);
    let mut pos = Vec::with_capacity(b * len);
    let mut its = Vec::with_capacity(b);
    for e in examples {
        its.push(&items[e.item]);
        let pad = len - e.tokens.len();
        let row: Vec<u32> = e
            .tokens
            .iter()
            .copied()
            .chain(std::iter::repeat_n(PAD, pad))
            .collect();
        pos.extend(token_positions(&row, cfg, tok));
        toks.extend(row);
        tgts.extend(
            e.targets
                .iter()
                .copied()
                .chain(std::iter::repeat_n(PAD, pad)),
        );
        ws.extend(
            e.weights
                .iter()
                .copied()
                .chain(std::iter::repeat_n(0.0, pad)),
        );
    }
    let (patches, history) = batch_tensors(&its, cfg, &dev)?;
    Ok(Batch {
        patches,
        history,
        tokens: Tensor::from_vec(toks, (b, len), &dev)?.to_dtype(DType::U32)?,
        positions: Tensor::from_vec(pos, (b, len), &dev)?,
        targets: Tensor::from_vec(tgts, b * len, &dev)?.to_dtype(DType::U32)?,
        weights: Tensor::from_vec(ws, b * len, &dev)?,
    })
}
