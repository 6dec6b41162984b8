//! A checkpoint is a directory: `model.safetensors` (weights named as in the
//! public implementation), `config.json`, `stats.json`, and for resuming
//! `training.json` + `optimizer.safetensors`. Loading names every missing,
//! unexpected or mis-shaped tensor.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

pub use crate::weights::{build_checked, read_json, read_tensors, write_json, write_tensors, CheckpointError};

use super::config::PolicyConfig;
use super::model::ImaginationModel;
use super::stats::NormStats;

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
pub const STATS: &str = "stats.json";
pub const TRAINING: &str = "training.json";
pub const OPTIMIZER: &str = "optimizer.safetensors";
pub const TRAINING_DATA: &str = "training_data.json";

/// What a checkpoint was trained on, so that an evaluation can refuse to
/// score it on scenes it has seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingData {
    pub dataset: String,
    pub episodes: usize,
    /// The sim's scene seed of every simulated episode, in order.
    pub sim_seeds: Vec<u32>,
}

/// `training_data.json`, or None for checkpoints that do not say.
pub fn read_training_data(dir: &Path) -> Result<Option<TrainingData>, CheckpointError> {
    let path = dir.join(TRAINING_DATA);
    if !path.exists() {
        return Ok(None);
    }
    read_json(&path).map(Some)
}

/// Progress saved with a checkpoint written during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    pub step: usize,
    /// The main optimiser's own step count, which differs from `step` after
    /// a warm start (absent in older checkpoints: equal to `step`).
    #[serde(default)]
    pub main_steps: Option<usize>,
    pub backbone_steps: usize,
    pub seed: u64,
    pub last_loss: Option<f64>,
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
    build_checked(tensors, path, device, |name| unused_by_config(name, config), |vb| ImaginationModel::new(config, vb))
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
