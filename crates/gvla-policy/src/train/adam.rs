//! AdamW with decoupled weight decay and global-norm gradient clipping. Written out (not
//! candle_nn's) so the moments can be checkpointed for an exact resume.

use crate::api::PolicyError;
use crate::model::params::{save_tensors, Params};
use candle_core::{backprop::GradStore, Device, Result, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

pub struct AdamW {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub step: usize,
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
}

impl AdamW {
    pub fn new(params: &Params, weight_decay: f64) -> Result<Self> {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (name, var) in params.vars() {
            m.insert(name.clone(), var.zeros_like()?);
            v.insert(name.clone(), var.zeros_like()?);
        }
        Ok(Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay,
            step: 0,
            m,
            v,
        })
    }

    /// One update. Every parameter must have a gradient: a missing one means a part of
    /// the graph is not differentiable and would silently never learn. Returns the
    /// global gradient norm before clipping.
    pub fn step(&mut self, params: &Params, grads: &GradStore, lr: f64, clip: f64) -> Result<f64> {
        let mut sq = 0f64;
        let mut gs = Vec::with_capacity(params.vars().len());
        for (name, var) in params.vars() {
            let g = grads
                .get(var.as_tensor())
                .ok_or_else(|| candle_core::Error::Msg(format!("no gradient for {name}")))?;
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            gs.push((name, var, g));
        }
        let norm = sq.sqrt();
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        for (name, var, g) in gs {
            let g = (g * scale)?;
            let (Some(m), Some(v)) = (self.m.get_mut(name), self.v.get_mut(name)) else {
                candle_core::bail!("optimizer state for {name} missing");
            };
            *m = ((&*m * self.beta1)? + (&g * (1.0 - self.beta1))?)?;
            *v = ((&*v * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let upd = ((&*m / bc1)? / ((&*v / bc2)?.sqrt()? + self.eps)?)?;
            // Decay matrices only: gains and the position table stay free.
            let decay = var.rank() >= 2 && name != "pos_embed";
            let w = var.as_tensor();
            let new = if decay {
                ((w * (1.0 - lr * self.weight_decay))? - (upd * lr)?)?
            } else {
                (w - (upd * lr)?)?
            };
            var.set(&new)?;
        }
        Ok(norm)
    }

    pub fn save(&self, path: &Path) -> std::result::Result<(), PolicyError> {
        let mut t: HashMap<String, Tensor> = HashMap::new();
        for (k, m) in &self.m {
            t.insert(format!("m.{k}"), m.clone());
        }
        for (k, v) in &self.v {
            t.insert(format!("v.{k}"), v.clone());
        }
        save_tensors(&t, path)
    }

    pub fn load(&mut self, path: &Path, step: usize) -> std::result::Result<(), PolicyError> {
        let ck = |reason: String| PolicyError::Checkpoint {
            path: path.display().to_string(),
            reason,
        };
        let t =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ck(e.to_string()))?;
        for (prefix, map) in [("m", &mut self.m), ("v", &mut self.v)] {
            for (k, slot) in map.iter_mut() {
                let name = format!("{prefix}.{k}");
                let x = t.get(&name).ok_or_else(|| ck(format!("{name} missing")))?;
                if x.dims() != slot.dims() {
                    return Err(ck(format!(
                        "{name}: shape {:?}, expected {:?}",
                        x.dims(),
                        slot.dims()
                    )));
                }
                *slot = x.clone();
            }
        }
        self.step = step;
        Ok(())
    }
}
