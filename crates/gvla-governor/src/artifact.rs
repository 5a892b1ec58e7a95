//! Router artifacts on disk: a JSON meta file and a safetensors file per router directory,
//! each written atomically (`gvla_data::write_atomic`, so a reader never sees half a
//! router), and tensors read back with their shapes checked.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::GovernorError;

/// An artifact that is present but wrong (bad JSON, format, tensor or shape).
pub(crate) fn bad(path: &Path, problem: impl Into<String>) -> GovernorError {
    GovernorError::Artifact {
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

/// Writes `value` as pretty JSON to `path`, atomically.
pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), GovernorError> {
    let json = serde_json::to_vec_pretty(value).map_err(|e| bad(path, e.to_string()))?;
    Ok(gvla_data::write_atomic(path, &json)?)
}

/// Reads the JSON file `path` into a `T`.
pub(crate) fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, GovernorError> {
    let text = std::fs::read(path).map_err(|source| GovernorError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&text).map_err(|e| bad(path, e.to_string()))
}

/// Writes named tensors as one safetensors file, atomically.
pub(crate) fn write_tensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
) -> Result<(), GovernorError> {
    let bytes = safetensors::serialize(tensors, None).map_err(|e| bad(path, e.to_string()))?;
    Ok(gvla_data::write_atomic(path, &bytes)?)
}

/// A safetensors file read into memory.
pub(crate) struct Tensors {
    path: PathBuf,
    map: HashMap<String, Tensor>,
}

impl Tensors {
    pub fn read(path: &Path) -> Result<Self, GovernorError> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| bad(path, e.to_string()))?;
        Ok(Self {
            path: path.to_path_buf(),
            map,
        })
    }

    /// The tensor `name`, which must have exactly `shape`, converted to `dtype`.
    pub fn get(&self, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor, GovernorError> {
        let t = self
            .map
            .get(name)
            .ok_or_else(|| bad(&self.path, format!("missing tensor `{name}`")))?;
        if t.dims() != shape {
            return Err(bad(
                &self.path,
                format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.dims()
                ),
            ));
        }
        Ok(t.to_dtype(dtype)?)
    }

    /// The tensor `name` of `shape` as a flat row-major vector of `f32`.
    pub fn f32s(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, GovernorError> {
        Ok(self
            .get(name, shape, DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    }

    /// The tensor `name` of `shape` as a flat row-major vector of `f64`.
    pub fn f64s(&self, name: &str, shape: &[usize]) -> Result<Vec<f64>, GovernorError> {
        Ok(self
            .get(name, shape, DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}
