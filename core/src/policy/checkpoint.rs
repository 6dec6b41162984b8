//! A checkpoint is a directory: `model.safetensors` (weights named as in the
//! public implementation), `config.json`, `stats.json`, and for resuming
//! `training.json` + `optimizer.safetensors`. Loading names every missing,
//! unexpected or mis-shaped tensor.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::config::PolicyConfig;
use super::model::ImaginationModel;
use super::stats::NormStats;

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
pub const STATS: &str = "stats.json";
pub const TRAINING: &str = "training.json";
pub const OPTIMIZER: &str = "optimizer.safetensors";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path}: the weights do not fit the config ({} problem(s)):\n  {}", problems.len(), problems.join("\n  "))]
    Tensors { path: PathBuf, problems: Vec<String> },
}

impl CheckpointError {
    pub fn file(path: &Path, message: impl std::fmt::Display) -> Self {
        CheckpointError::File { path: path.to_path_buf(), message: message.to_string() }
    }
}

/// Progress saved with a checkpoint written during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    pub step: usize,
    pub backbone_steps: usize,
    pub seed: u64,
    pub last_loss: Option<f64>,
}

pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, CheckpointError> {
    let text = std::fs::read_to_string(path).map_err(|e| CheckpointError::file(path, e))?;
    serde_json::from_str(&text).map_err(|e| CheckpointError::file(path, e))
}

pub fn read_config(dir: &Path) -> Result<PolicyConfig, CheckpointError> {
    let path = dir.join(CONFIG);
    let config: PolicyConfig = read_json(&path)?;
    config.validate().map_err(|e| CheckpointError::file(&path, e))?;
    Ok(config)
}

pub fn read_stats(dir: &Path, config: &PolicyConfig) -> Result<NormStats, CheckpointError> {
    let path = dir.join(STATS);
    let stats: NormStats = read_json(&path)?;
    stats
        .check(config.state_dim, config.action_dim, config.token_dim())
        .map_err(|e| CheckpointError::file(&path, e))?;
    Ok(stats)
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

/// Decoder layers past `decoder_output_layer` are stored (the public
/// checkpoints have them) but never run, so they are not loaded.
fn unused_by_config(name: &str, config: &PolicyConfig) -> bool {
    let Some(rest) = name.strip_prefix("model.transformer.decoder.layers.") else { return false };
    let index = rest.split('.').next().and_then(|i| i.parse::<usize>().ok());
    index.is_some_and(|i| i >= config.decoder_layers_run() && i < config.decoder_layers)
}

/// Builds the model from `tensors` (read from `path`), listing every
/// missing, mis-shaped and unexpected tensor at once.
pub fn model_from_tensors(
    config: &PolicyConfig,
    tensors: HashMap<String, Tensor>,
    path: &Path,
    device: &Device,
) -> Result<ImaginationModel, CheckpointError> {
    let mut names: Vec<String> = tensors.keys().cloned().collect();
    names.sort();
    let notes = Arc::new(Mutex::new(Notes::default()));
    let backend = CheckedTensors { tensors, notes: notes.clone() };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
    let built = ImaginationModel::new(config, vb);
    let Notes { requested, mut problems } = std::mem::take(&mut *notes.lock().unwrap());
    for name in names.iter().filter(|n| !requested.contains(*n) && !unused_by_config(n, config)) {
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

/// Writes weights, config and stats into `dir` (created if needed).
pub fn save(
    dir: &Path,
    config: &PolicyConfig,
    stats: &NormStats,
    weights: &HashMap<String, Tensor>,
) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(|e| CheckpointError::file(dir, e))?;
    write_tensors(weights, &dir.join(WEIGHTS))?;
    write_json(config, &dir.join(CONFIG))?;
    write_json(stats, &dir.join(STATS))
}
