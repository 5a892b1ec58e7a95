//! AdamW with decoupled weight decay and global-norm gradient clipping. Written out (not
//! candle_nn's) so the moments can be checkpointed for an exact resume.

use crate::api::PolicyError;
use crate::model::params::{save_tensors, Params};
use candle_core::{backprop::GradStore, Device, Result, Tensor};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

pub struct AdamW {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub step: usize,
    m: BTreeMap<String, Moment>,
    v: BTreeMap<String, Moment>,
}

/// One parameter's moment: its values and the parameter's shape.
struct Moment {
    data: Vec<f32>,
    shape: Vec<usize>,
}

impl Moment {
    fn zeros(shape: &[usize]) -> Self {
        Self {
            data: vec![0.0; shape.iter().product()],
            shape: shape.to_vec(),
        }
    }

    fn tensor(&self) -> Result<Tensor> {
        Tensor::from_slice(&self.data, self.shape.as_slice(), &Device::Cpu)
    }
}

/// The scalars of one update, in f32 as the elementwise loop uses them.
#[derive(Clone, Copy)]
struct Coefs {
    scale: f32,
    beta1: f32,
    beta2: f32,
    bc1: f32,
    bc2: f32,
    eps: f32,
    lr: f32,
    keep: f32,
}

/// One parameter's update in place on `m`, `v` and `w`: every element once.
///
/// Why one loop: the update composed from tensor ops made about 20 passes per parameter,
/// each allocating a buffer, on one thread after the shards' backward (BENCHMARKS.md,
/// session 14).
fn update(c: Coefs, g: &[f32], m: &mut [f32], v: &mut [f32], w: &mut [f32]) {
    for (((gi, mi), vi), wi) in g.iter().zip(m).zip(v).zip(w) {
        let g = gi * c.scale;
        *mi = c.beta1 * *mi + (1.0 - c.beta1) * g;
        *vi = c.beta2 * *vi + (1.0 - c.beta2) * g * g;
        let upd = (*mi / c.bc1) / ((*vi / c.bc2).sqrt() + c.eps);
        *wi = c.keep * *wi - c.lr * upd;
    }
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl AdamW {
    pub fn new(params: &Params, weight_decay: f64) -> Result<Self> {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (name, var) in params.vars() {
            m.insert(name.clone(), Moment::zeros(var.dims()));
            v.insert(name.clone(), Moment::zeros(var.dims()));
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
    /// global gradient norm before clipping. Parameters update in parallel (each on its
    /// own, so the result does not depend on the thread count); the norm sums each
    /// parameter's squares in f64, in name order.
    pub fn step(&mut self, params: &Params, grads: &GradStore, lr: f64, clip: f64) -> Result<f64> {
        let mut jobs = Vec::with_capacity(params.vars().len());
        if params.vars().len() != self.m.len() {
            candle_core::bail!("optimizer state for another parameter set");
        }
        for ((name, var), ((mk, m), v)) in params
            .vars()
            .iter()
            .zip(self.m.iter_mut().zip(self.v.values_mut()))
        {
            if mk != name {
                candle_core::bail!("optimizer state for {name} missing");
            }
            let g = grads
                .get(var.as_tensor())
                .ok_or_else(|| candle_core::Error::Msg(format!("no gradient for {name}")))?;
            if m.shape != var.dims() || g.dims() != var.dims() {
                candle_core::bail!("optimizer state or gradient of {name} has another shape");
            }
            jobs.push((name, var, values(g)?, m, v));
        }
        let sq: Vec<f64> = jobs
            .par_iter()
            .map(|(.., g, _, _)| g.iter().map(|&x| f64::from(x) * f64::from(x)).sum())
            .collect();
        let norm = sq.iter().sum::<f64>().sqrt();
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        let c = Coefs {
            scale: scale as f32,
            beta1: self.beta1 as f32,
            beta2: self.beta2 as f32,
            bc1: (1.0 - self.beta1.powi(t)) as f32,
            bc2: (1.0 - self.beta2.powi(t)) as f32,
            eps: self.eps as f32,
            lr: lr as f32,
            keep: 1.0,
        };
        let wd = self.weight_decay;
        jobs.into_par_iter()
            .try_for_each(|(name, var, g, m, v)| -> Result<()> {
                // Decay matrices only: gains and the position table stay free.
                let decay = var.rank() >= 2 && name != "pos_embed";
                let keep = if decay { (1.0 - lr * wd) as f32 } else { 1.0 };
                let mut w = values(var.as_tensor())?;
                update(Coefs { keep, ..c }, &g, &mut m.data, &mut v.data, &mut w);
                var.set(&Tensor::from_vec(w, var.dims(), &Device::Cpu)?)
            })?;
        Ok(norm)
    }

    pub fn save(&self, path: &Path) -> std::result::Result<(), PolicyError> {
        let mut t: HashMap<String, Tensor> = HashMap::new();
        for (prefix, map) in [("m", &self.m), ("v", &self.v)] {
            for (k, x) in map {
                let x = x
                    .tensor()
                    .map_err(|e| PolicyError::Model(format!("optimizer state {k}: {e}")))?;
                t.insert(format!("{prefix}.{k}"), x);
            }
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
                if x.dims() != slot.shape.as_slice() {
                    return Err(ck(format!(
                        "{name}: shape {:?}, expected {:?}",
                        x.dims(),
                        slot.shape
                    )));
                }
                slot.data = values(x).map_err(|e| ck(format!("{name}: {e}")))?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Params {
        let specs = vec![
            ("a.weight".to_string(), vec![5, 3], 0.5f32),
            ("ln.weight".to_string(), vec![3], 0.0),
            ("pos_embed".to_string(), vec![4, 3], 0.5),
        ];
        Params::init(&specs, 7, &Device::Cpu).unwrap()
    }

    /// A loss touching every parameter, so each has a gradient.
    fn grads(p: &Params, k: f64) -> GradStore {
        let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
        for v in p.vars().values() {
            let t = ((v.as_tensor() * k).unwrap().sin().unwrap() * 3.0).unwrap();
            loss = (loss + t.sqr().unwrap().sum_all().unwrap()).unwrap();
        }
        loss.backward().unwrap()
    }

    /// The update as it was composed from tensor ops (f32 tensors, f64 scalars).
    fn reference(w: &Tensor, g: &Tensor, m: &mut Tensor, v: &mut Tensor, s: [f64; 6]) -> Tensor {
        let [scale, lr, bc1, bc2, keep, eps] = s;
        let g = (g * scale).unwrap();
        *m = ((&*m * 0.9).unwrap() + (&g * 0.1).unwrap()).unwrap();
        *v = ((&*v * 0.95).unwrap() + (g.sqr().unwrap() * 0.05).unwrap()).unwrap();
        let den = ((&*v / bc2).unwrap().sqrt().unwrap() + eps).unwrap();
        let upd = ((&*m / bc1).unwrap() / den).unwrap();
        ((w * keep).unwrap() - (upd * lr).unwrap()).unwrap()
    }

    /// Three clipped steps against the composed reference: weights within float rounding,
    /// decay on matrices except the position table, and the norm returned before clipping.
    #[test]
    fn the_fused_update_matches_the_composed_one() {
        let p = params();
        let mut opt = AdamW::new(&p, 0.1).unwrap();
        let mut want: BTreeMap<String, (Tensor, Tensor, Tensor)> = BTreeMap::new();
        for (n, v) in p.vars() {
            let z = v.zeros_like().unwrap();
            want.insert(n.clone(), (v.as_tensor().copy().unwrap(), z.clone(), z));
        }
        let (lr, clip) = (0.05, 0.5);
        for step in 1..=3 {
            let g = grads(&p, step as f64);
            let mut sq = 0f64;
            for v in p.vars().values() {
                let gv = g.get(v.as_tensor()).unwrap();
                sq += f64::from(
                    gv.sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap(),
                );
            }
            let norm = opt.step(&p, &g, lr, clip).unwrap();
            assert!((norm - sq.sqrt()).abs() < 1e-4 * norm);
            assert!(norm > clip, "the test should clip");
            let (bc1, bc2) = (1.0 - 0.9f64.powi(step), 1.0 - 0.95f64.powi(step));
            for (n, v) in p.vars() {
                let (w, m, s) = want.get_mut(n).unwrap();
                let keep = if n == "a.weight" { 1.0 - lr * 0.1 } else { 1.0 };
                let gv = g.get(v.as_tensor()).unwrap();
                *w = reference(w, gv, m, s, [clip / norm, lr, bc1, bc2, keep, 1e-8]);
                let d = crate::model::ops::tests::max_abs_diff(w, v.as_tensor());
                assert!(d < 1e-6, "{n} off by {d} at step {step}");
            }
        }
    }

    #[test]
    fn moments_round_trip_and_a_missing_gradient_is_named() {
        let p = params();
        let mut opt = AdamW::new(&p, 0.1).unwrap();
        opt.step(&p, &grads(&p, 1.0), 0.01, 0.0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adam.safetensors");
        opt.save(&path).unwrap();
        let mut back = AdamW::new(&p, 0.1).unwrap();
        back.load(&path, 1).unwrap();
        for (a, b) in opt.m.values().zip(back.m.values()) {
            assert_eq!(a.data, b.data);
        }
        for (a, b) in opt.v.values().zip(back.v.values()) {
            assert_eq!(a.data, b.data);
        }
        let empty = Tensor::new(1f32, &Device::Cpu).unwrap().backward().unwrap();
        let e = opt.step(&p, &empty, 0.01, 0.0).unwrap_err().to_string();
        assert!(e.contains("no gradient for"), "{e}");
    }
}
