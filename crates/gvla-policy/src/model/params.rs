//! Named trainable parameters: seeded initialisation, safetensors save/load.

use crate::api::PolicyError;
use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Parameters by name, in a stable (sorted) order so that optimiser state and
/// checkpoints line up across runs.
#[derive(Clone, Default)]
pub struct Params {
    vars: BTreeMap<String, Var>,
}

/// Standard normal by Box–Muller from a seeded stream (candle's CPU RNG cannot be seeded).
fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

impl Params {
    /// Initialises every spec `(name, shape, std)`; std 0 means a gain of ones.
    pub fn init(
        specs: &[(String, Vec<usize>, f32)],
        seed: u64,
        dev: &Device,
    ) -> candle_core::Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut vars = BTreeMap::new();
        for (name, shape, std) in specs {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = if *std == 0.0 {
                vec![1.0; n]
            } else {
                (0..n).map(|_| normal(&mut rng) * std).collect()
            };
            let t = Tensor::from_vec(data, shape.as_slice(), dev)?;
            vars.insert(name.clone(), Var::from_tensor(&t)?);
        }
        Ok(Self { vars })
    }

    pub fn get(&self, name: &str) -> candle_core::Result<Tensor> {
        self.vars
            .get(name)
            .map(|v| v.as_tensor().clone())
            .ok_or_else(|| candle_core::Error::Msg(format!("missing parameter {name}")))
    }

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn num_params(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Loads a safetensors file and checks it against the expected specs (names and shapes).
    pub fn load(
        path: &Path,
        specs: &[(String, Vec<usize>, f32)],
        dev: &Device,
    ) -> Result<Self, PolicyError> {
        let ck = |reason: String| PolicyError::Checkpoint {
            path: path.display().to_string(),
            reason,
        };
        let tensors = candle_core::safetensors::load(path, dev).map_err(|e| ck(e.to_string()))?;
        let mut vars = BTreeMap::new();
        for (name, shape, _) in specs {
            let t = tensors
                .get(name)
                .ok_or_else(|| ck(format!("tensor {name} missing")))?;
            if t.dims() != shape.as_slice() {
                return Err(ck(format!(
                    "tensor {name}: shape {:?}, config says {shape:?}",
                    t.dims()
                )));
            }
            let t = t
                .to_dtype(candle_core::DType::F32)
                .map_err(|e| ck(e.to_string()))?;
            vars.insert(
                name.clone(),
                Var::from_tensor(&t).map_err(|e| ck(e.to_string()))?,
            );
        }
        Ok(Self { vars })
    }

    /// FNV-1a 64 of every parameter's name, shape and f32 values (little-endian), in name
    /// order: the weights' identity, e.g. for the provenance of a resumable scoring run.
    pub fn digest(&self) -> candle_core::Result<u64> {
        let mut h = 0;
        for (name, v) in &self.vars {
            h = gvla_core::fnv1a64(name.as_bytes(), h);
            for d in v.dims() {
                h = gvla_core::fnv1a64(&(*d as u64).to_le_bytes(), h);
            }
            let values = v
                .as_tensor()
                .flatten_all()?
                .to_dtype(candle_core::DType::F32)?
                .to_vec1::<f32>()?;
            let bytes: Vec<u8> = values.iter().flat_map(|x| x.to_le_bytes()).collect();
            h = gvla_core::fnv1a64(&bytes, h);
        }
        Ok(h)
    }

    /// Writes all parameters atomically.
    pub fn save(&self, path: &Path) -> Result<(), PolicyError> {
        save_tensors(&self.tensors(), path)
    }
}

/// Safetensors bytes written through the workspace's one atomic writer
/// (`gvla_data::write_atomic`: temp file, fsync, 0644, rename), so a killed run never
/// leaves a truncated checkpoint and the file has the same mode as every other output.
pub(crate) fn save_tensors(
    tensors: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<(), PolicyError> {
    let bytes = safetensors::serialize(tensors, None).map_err(|e| PolicyError::Checkpoint {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    crate::io::write_atomic(path, &bytes)
}
