//! Weight files shared by the policy and the tokenizer: safetensors and JSON
//! written atomically, and a `VarBuilder` backend that lists every missing,
//! mis-shaped or unexpected tensor of a checkpoint at once.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path}: the weights do not fit the config ({} problem(s)):\n  {}", problems.len(), problems.join("\n  "))]
    Tensors { path: PathBuf, problems: Vec<String> },
}

/// A field of a configuration or statistics file that is wrong, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {why}")]
pub struct FieldError {
    pub field: String,
    pub why: String,
}

impl FieldError {
    pub fn new(field: &str, why: impl Into<String>) -> Self {
        Self { field: field.to_string(), why: why.into() }
    }
}

impl CheckpointError {
    pub fn file(path: &Path, message: impl std::fmt::Display) -> Self {
        CheckpointError::File { path: path.to_path_buf(), message: message.to_string() }
    }
}

pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, CheckpointError> {
    let text = std::fs::read_to_string(path).map_err(|e| CheckpointError::file(path, e))?;
    serde_json::from_str(&text).map_err(|e| CheckpointError::file(path, e))
}

pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>, CheckpointError> {
    if !path.exists() {
        return Err(CheckpointError::file(path, "no such file"));
    }
    candle_core::safetensors::load(path, device).map_err(|e| CheckpointError::file(path, e))
}

/// What a build asked for and what did not fit.
#[derive(Default)]
struct Notes {
    requested: HashSet<String>,
    problems: Vec<String>,
}

/// Serves a model's tensors from a loaded file and writes down what is
/// missing or mis-shaped instead of stopping at the first.
struct CheckedTensors {
    tensors: HashMap<String, Tensor>,
    notes: Arc<Mutex<Notes>>,
}

impl SimpleBackend for CheckedTensors {
    fn get(&self, s: Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut notes = self.notes.lock().unwrap();
        notes.requested.insert(name.to_string());
        match self.tensors.get(name) {
            Some(t) if t.shape() == &s => t.to_dtype(dtype)?.to_device(dev),
            Some(t) => {
                notes.problems.push(format!(
                    "tensor `{name}` has shape {:?}, the model expects {:?}",
                    t.dims(),
                    s.dims()
                ));
                Tensor::zeros(s, dtype, dev)
            }
            None => {
                notes.problems.push(format!("tensor `{name}` is missing (the model expects shape {:?})", s.dims()));
                Tensor::zeros(s, dtype, dev)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.notes.lock().unwrap().requested.insert(name.to_string());
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("tensor `{name}` is missing"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Builds a model from `tensors` (read from `path`) and fails with every
/// problem at once. Stored tensors for which `unused` holds may stay unread.
pub fn build_checked<M>(
    tensors: HashMap<String, Tensor>,
    path: &Path,
    device: &Device,
    unused: impl Fn(&str) -> bool,
    build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
) -> Result<M, CheckpointError> {
    let mut names: Vec<String> = tensors.keys().cloned().collect();
    names.sort();
    let notes = Arc::new(Mutex::new(Notes::default()));
    let backend = CheckedTensors { tensors, notes: notes.clone() };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
    let built = build(vb);
    let Notes { requested, mut problems } = std::mem::take(&mut *notes.lock().unwrap());
    for name in names.iter().filter(|n| !requested.contains(*n) && !unused(n)) {
        problems.push(format!("tensor `{name}` is not part of the model"));
    }
    match built {
        Ok(model) if problems.is_empty() => Ok(model),
        Ok(_) => Err(CheckpointError::Tensors { path: path.to_path_buf(), problems }),
        Err(e) => {
            problems.push(e.to_string());
            Err(CheckpointError::Tensors { path: path.to_path_buf(), problems })
        }
    }
}

/// Writes `tensors` as safetensors atomically (a temporary file, then rename).
pub fn write_tensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("safetensors.partial");
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| CheckpointError::file(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| CheckpointError::file(path, e))
}

pub fn write_json<T: Serialize>(value: &T, path: &Path) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("json.partial");
    let text = serde_json::to_string_pretty(value).map_err(|e| CheckpointError::file(path, e))?;
    std::fs::write(&tmp, text + "\n").map_err(|e| CheckpointError::file(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| CheckpointError::file(path, e))
}
