//! Checkpoint weights: one `model.safetensors`, or the shards named by
//! `model.safetensors.index.json`. Every tensor is checked (dtype F32, F16 or BF16, converted to
//! f32; shape where it is taken) and errors name the file and the tensor.

use crate::config::{ckpt_err, read_json};
use candle_core::{DType, Device, Tensor};
use gvla_policy::PolicyError;
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const SINGLE_FILE: &str = "model.safetensors";

/// All tensors of a checkpoint, f32 on `device`, each with the file it came from.
pub struct Weights {
    tensors: HashMap<String, (Tensor, PathBuf)>,
    source: PathBuf,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Weights({} tensors from {})",
            self.tensors.len(),
            self.source.display()
        )
    }
}

/// The shard files of a checkpoint directory, in a stable order.
pub fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, PolicyError> {
    let index = dir.join(INDEX_FILE);
    if index.is_file() {
        let doc = read_json(&index)?;
        let map = doc
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| ckpt_err(&index, "no `weight_map` object"))?;
        let mut files = BTreeSet::new();
        for (name, file) in map {
            let file = file
                .as_str()
                .ok_or_else(|| ckpt_err(&index, format!("weight_map.{name} is not a file name")))?;
            if file.contains('/') || file.contains('\\') || file.starts_with('.') {
                return Err(ckpt_err(
                    &index,
                    format!("weight_map.{name}: shard {file:?} outside the directory"),
                ));
            }
            files.insert(file.to_string());
        }
        let mut out = Vec::new();
        for f in files {
            let p = dir.join(&f);
            if !p.is_file() {
                return Err(ckpt_err(
                    &index,
                    format!("weight_map names shard {f:?}, which is missing"),
                ));
            }
            out.push(p);
        }
        Ok(out)
    } else if dir.join(SINGLE_FILE).is_file() {
        Ok(vec![dir.join(SINGLE_FILE)])
    } else {
        Err(ckpt_err(
            dir,
            format!("neither {INDEX_FILE} nor {SINGLE_FILE}"),
        ))
    }
}

impl Weights {
    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let mut tensors = HashMap::new();
        for file in shard_files(dir)? {
            let loaded = candle_core::safetensors::load(&file, device)
                .map_err(|e| ckpt_err(&file, format!("not a safetensors file: {e}")))?;
            for (name, t) in loaded {
                let t = match t.dtype() {
                    DType::F32 => t,
                    DType::F16 | DType::BF16 => t
                        .to_dtype(DType::F32)
                        .map_err(|e| ckpt_err(&file, e.to_string()))?,
                    other => {
                        return Err(ckpt_err(
                            &file,
                            format!("tensor {name}: dtype {other:?}, expected F32, F16 or BF16"),
                        ))
                    }
                };
                tensors.insert(name, (t, file.clone()));
            }
        }
        Ok(Self {
            tensors,
            source: dir.to_path_buf(),
        })
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// The tensor `name`, checked to have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor, PolicyError> {
        let (t, file) = self.tensors.get(name).ok_or_else(|| {
            ckpt_err(
                &self.source,
                format!("tensor {name} is missing from the checkpoint"),
            )
        })?;
        if t.dims() != shape {
            return Err(ckpt_err(
                file,
                format!(
                    "tensor {name}: shape {:?}, expected {shape:?} (from config.json)",
                    t.dims()
                ),
            ));
        }
        Ok(t.clone())
    }

    /// A linear layer `prefix.weight` (out × in) with `prefix.bias` where `bias`.
    pub fn linear(
        &self,
        prefix: &str,
        inp: usize,
        out: usize,
        bias: bool,
    ) -> Result<candle_nn::Linear, PolicyError> {
        let w = self.get(&format!("{prefix}.weight"), &[out, inp])?;
        let b = if bias {
            Some(self.get(&format!("{prefix}.bias"), &[out])?)
        } else {
            None
        };
        Ok(candle_nn::Linear::new(w, b))
    }
}
