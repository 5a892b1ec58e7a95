//! The student's forward pass on the micro-VLA backbone: M latent reasoning steps (the last
//! final-layer hidden state, through a learned d×d map, fed back as the next input
//! embedding: no token is sampled), then ONE parallel forward of `ACT` plus K learned
//! spatial query tokens; the queries' final states go through a 2-output head to the
//! waypoints' residual to constant velocity. The same functions serve training (the graph
//! is kept for backprop) and inference (`LatentVla`).

use crate::baselines::constant_velocity;
use crate::inputs::Prepared;
use crate::latent::config::LatentConfig;
use crate::model::net::{KvCache, MicroVlaNet, ModelConfig, RowKv};
use crate::model::ops::linear;
use crate::model::params::Params;
use crate::tokens::codebook::heading_of_motion;
use crate::tokens::tokenizer::{ACT, SLOW};
use candle_core::{DType, Device, Result, Tensor};
use gvla_core::Waypoint;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Position ids of the M latent steps and of the readout (`ACT`, then the K queries).
///
/// With the shared waypoint layout (`positions`), latent j takes the j-th reasoning-word
/// slot (P + H + j) and the readout takes exactly the teacher's answer positions: `ACT` at
/// P, query k at P + 1 + k (the k-th waypoint token's). So every position the student uses
/// was trained by the teacher. The legacy layout is sequential.
pub(crate) fn layout(model: &ModelConfig, l: &LatentConfig) -> (Vec<u32>, Vec<u32>) {
    let p = model.prefix_len() as u32;
    let (m, k) = (l.latents as u32, l.queries as u32);
    if model.action_positions == 0 || l.queries > model.action_positions {
        let lat = (1..=m).map(|j| p + j).collect();
        let read = (0..=k).map(|j| p + m + 1 + j).collect();
        return (lat, read);
    }
    let h = model.action_positions as u32;
    let lat = (1..=m).map(|j| p + h + j).collect();
    let read = std::iter::once(p)
        .chain((0..k).map(|j| p + 1 + j))
        .collect();
    (lat, read)
}

/// The backbone plus the latent tier's own parameters.
pub(crate) struct LatentNet {
    pub(crate) net: MicroVlaNet,
    pub(crate) cfg: LatentConfig,
    in_proj: Tensor,
    queries: Tensor,
    head: Tensor,
    /// `[K, 2]` readout scale, metres.
    scale: Tensor,
    lat_pos: Vec<u32>,
    read_pos: Vec<u32>,
    /// Transformer forwards run so far (tests check the readout is one of them).
    forwards: AtomicUsize,
}

/// What one readout produced: the answer-position state and the waypoint residuals.
pub(crate) struct Readout {
    /// Final hidden state at `ACT` `[B, d]` (L_distill's student side).
    pub answer: Tensor,
    /// Residual to constant velocity, metres, `[B, K, 2]`.
    pub residual: Tensor,
}

fn u32s(v: Vec<u32>, shape: (usize, usize)) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)
}

impl LatentNet {
    pub fn new(model: &ModelConfig, cfg: &LatentConfig, p: &Params) -> Result<Self> {
        let scale: Vec<f32> = cfg
            .readout_scale
            .iter()
            .flat_map(|s| [s[0] as f32, s[1] as f32])
            .collect();
        let (lat_pos, read_pos) = layout(model, cfg);
        Ok(Self {
            net: MicroVlaNet::new(model, p)?,
            cfg: cfg.clone(),
            in_proj: p.get("latent.in_proj")?,
            queries: p.get("latent.queries")?,
            head: p.get("latent.head")?,
            scale: Tensor::from_vec(scale, (cfg.queries, 2), &Device::Cpu)?,
            lat_pos,
            read_pos,
            forwards: AtomicUsize::new(0),
        })
    }

    pub fn forward_calls(&self) -> usize {
        self.forwards.load(Ordering::Relaxed)
    }

    fn count(&self) {
        self.forwards.fetch_add(1, Ordering::Relaxed);
    }

    /// Prefill of prefix + `SLOW` into a fresh cache; returns the hidden after `SLOW` `[B, d]`.
    pub fn prefill_slow(
        &self,
        patches: &Tensor,
        history: &Tensor,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        self.count();
        let (instr, pos) = self.slow_instruction(patches.dim(0)?)?;
        // `prefill` returns every position's state, prefix included: `SLOW` is the last.
        let h = self.net.prefill(patches, history, &instr, &pos, cache)?;
        h.narrow(1, h.dim(1)? - 1, 1)?.squeeze(1)
    }

    /// The `SLOW` token after the prefix, `[B, 1]` ids and positions.
    fn slow_instruction(&self, b: usize) -> Result<(Tensor, Tensor)> {
        let instr = u32s(vec![SLOW; b], (b, 1))?;
        let pos = u32s(vec![self.net.config().prefix_len() as u32; b], (b, 1))?;
        Ok((instr, pos))
    }

    /// [`LatentNet::prefill_slow`] on per-row caches (`MicroVlaNet::prefill_rows`: the
    /// inference prefill); returns the rows and the hidden after `SLOW` `[B, d]`.
    pub fn prefill_slow_rows(
        &self,
        patches: &Tensor,
        history: &Tensor,
    ) -> Result<(Vec<RowKv>, Tensor)> {
        self.count();
        let (instr, pos) = self.slow_instruction(patches.dim(0)?)?;
        let (rows, h) = self.net.prefill_rows(patches, history, &instr, &pos)?;
        Ok((rows, h.narrow(1, h.dim(1)? - 1, 1)?.squeeze(1)?))
    }

    /// Appends `SLOW` to one row that holds the shared image+history prefix only; returns
    /// the hidden after it `[1, d]`.
    pub fn step_slow_row(&self, row: &mut RowKv) -> Result<Tensor> {
        self.count();
        let p = self.net.config().prefix_len() as u32;
        self.net.step_rows(&[SLOW], &[p], &mut [row])
    }

    /// M latent steps from the hidden after `SLOW` `[B, d]`: each feeds the previous final
    /// state back (through `in_proj`) as the next input embedding. Returns the latents
    /// `[B, M, d]` (the verbalizer's memory).
    pub fn think(&self, cache: &mut KvCache, last: &Tensor) -> Result<Tensor> {
        self.think_with(last, |x, pos| self.net.extend(x, pos, cache))
    }

    /// [`LatentNet::think`] on per-row caches (the row decoder's step: inference only).
    pub fn think_rows(&self, rows: &mut [&mut RowKv], last: &Tensor) -> Result<Tensor> {
        self.think_with(last, |x, pos| self.net.extend_rows(x, pos, rows))
    }

    /// The latent steps, each appended through `extend(inputs [B, 1, d], pos [B, 1])`.
    fn think_with(
        &self,
        last: &Tensor,
        mut extend: impl FnMut(&Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let b = last.dim(0)?;
        let mut h = last.clone();
        let mut zs = Vec::with_capacity(self.cfg.latents);
        for &p in &self.lat_pos {
            self.count();
            let x = h.matmul(&self.in_proj.t()?)?.unsqueeze(1)?;
            let pos = u32s(vec![p; b], (b, 1))?;
            h = extend(&x, &pos)?.squeeze(1)?;
            zs.push(h.clone());
        }
        Tensor::stack(&zs, 1)
    }

    /// The readout: `ACT` and the K queries in ONE forward after the latents.
    pub fn read(&self, cache: &mut KvCache, b: usize) -> Result<Readout> {
        self.read_with(b, |x, pos| self.net.extend(x, pos, cache))
    }

    /// [`LatentNet::read`] on per-row caches (inference only).
    pub fn read_rows(&self, rows: &mut [&mut RowKv]) -> Result<Readout> {
        let b = rows.len();
        self.read_with(b, |x, pos| self.net.extend_rows(x, pos, rows))
    }

    /// The readout through `extend(inputs [B, K + 1, d], pos [B, K + 1])`.
    fn read_with(
        &self,
        b: usize,
        extend: impl FnOnce(&Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Readout> {
        self.count();
        let d = self.net.config().d_model;
        let k = self.cfg.queries;
        let act = self
            .net
            .embed_tokens(&Tensor::from_vec(vec![ACT], 1, &Device::Cpu)?)?
            .unsqueeze(0)?
            .broadcast_as((b, 1, d))?;
        let q = self.queries.unsqueeze(0)?.broadcast_as((b, k, d))?;
        let x = Tensor::cat(&[act, q], 1)?;
        let pos: Vec<u32> = (0..b).flat_map(|_| self.read_pos.clone()).collect();
        let out = extend(&x, &u32s(pos, (b, k + 1))?)?;
        let answer = out.narrow(1, 0, 1)?.squeeze(1)?;
        let residual = linear(&out.narrow(1, 1, k)?, &self.head)?.broadcast_mul(&self.scale)?;
        Ok(Readout { answer, residual })
    }
}

/// Constant-velocity positions `[B, K, 2]` of each item (the residual's origin).
pub(crate) fn cv_tensor(items: &[&Prepared], k: usize) -> Result<Tensor> {
    let v: Vec<f32> = items
        .iter()
        .flat_map(|it| constant_velocity(&it.raw_history, k))
        .flat_map(|w| [w.dx as f32, w.dy as f32])
        .collect();
    Tensor::from_vec(v, (items.len(), k, 2), &Device::Cpu)?.to_dtype(DType::F32)
}

/// The plan of each row: constant velocity plus the residual, heading from the motion
/// (`heading_of_motion`, the codebook's rule). `None` for a row with a non-finite value.
pub(crate) fn plans(items: &[&Prepared], residual: &Tensor) -> Result<Vec<Option<Vec<Waypoint>>>> {
    let r: Vec<Vec<Vec<f32>>> = residual.to_vec3()?;
    Ok(items
        .iter()
        .zip(r)
        .map(|(it, rows)| {
            let cv = constant_velocity(&it.raw_history, rows.len());
            let (mut prev, mut heading) = ((0.0, 0.0), 0.0);
            let mut out = Vec::with_capacity(rows.len());
            for (c, d) in cv.iter().zip(&rows) {
                let p = (c.dx + d[0] as f64, c.dy + d[1] as f64);
                if !(p.0.is_finite() && p.1.is_finite()) {
                    return None;
                }
                heading = heading_of_motion(heading, prev, p);
                out.push(Waypoint::new(p.0, p.1, heading));
                prev = p;
            }
            Some(out)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latents_take_word_slots_and_the_readout_the_teachers_answer_positions() {
        let m = ModelConfig::default();
        let l = LatentConfig::default();
        let p = m.prefix_len() as u32;
        let h = m.action_positions as u32;
        let (lat, read) = layout(&m, &l);
        // The j-th latent sits where the teacher's j-th reasoning word does.
        assert_eq!(lat, (1..=6).map(|j| p + h + j).collect::<Vec<_>>());
        // `ACT` at P (as after a chain of thought), query k at the k-th waypoint token's.
        assert_eq!(read[0], p);
        assert_eq!(read[1..], (p + 1..=p + 24).collect::<Vec<_>>()[..]);
        assert!(l.validate(&m).is_ok());
        // The legacy sequential layout of old checkpoints.
        let legacy = ModelConfig {
            action_positions: 0,
            ..m.clone()
        };
        let (lat, read) = layout(&legacy, &l);
        assert_eq!((lat[0], read[0], read[1]), (p + 1, p + 7, p + 8));
        // Positions beyond max_seq, a wrong scale length or M = 0 are refused.
        for bad in [
            LatentConfig {
                latents: 200,
                ..l.clone()
            },
            LatentConfig {
                readout_scale: vec![[1.0, 1.0]; 3],
                ..l.clone()
            },
            LatentConfig {
                latents: 0,
                ..l.clone()
            },
        ] {
            assert!(bad.validate(&m).is_err());
        }
    }
}
