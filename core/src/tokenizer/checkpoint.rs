//! A tokenizer checkpoint is a directory: `model.safetensors` (names as in
//! the public Cosmos checkpoint), `config.json` (a [`TokenizerConfig`]),
//! and from training `training.json`, `optimizer.safetensors` and
//! `eval.json` (held-out PSNR).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::config::TokenizerConfig;
use super::model::VideoTokenizer;
use crate::weights::{build_checked, read_json, read_tensors, write_json, write_tensors, CheckpointError};

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
pub const TRAINING: &str = "training.json";
pub const OPTIMIZER: &str = "optimizer.safetensors";
pub const EVAL: &str = "eval.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    pub step: usize,
    pub seed: u64,
    /// The clip the training samples: frames, rows, columns.
    pub clip: (usize, usize, usize),
    pub last_loss: Option<f64>,
}

/// Reconstruction quality on held-out episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub psnr_db: f64,
    /// PSNR of predicting every frame as the mean frame of the held-out set.
    pub baseline_psnr_db: f64,
    pub frames: usize,
    /// PSNR on the moving pixels (those that differ from the held-out set's
    /// mean frame, see [`super::metrics`]), of the reconstruction and of the
    /// mean frame; absent in reports written before they were measured.
    #[serde(default)]
    pub moving_psnr_db: Option<f64>,
    #[serde(default)]
    pub baseline_moving_psnr_db: Option<f64>,
    #[serde(default)]
    pub moving_fraction: Option<f64>,
    /// The red cube's pixels per true frame, and the share of them that are
    /// red in the reconstruction too.
    #[serde(default)]
    pub cube_pixels_per_frame: Option<f64>,
    #[serde(default)]
    pub cube_kept: Option<f64>,
}

pub fn read_config(dir: &Path) -> Result<TokenizerConfig, CheckpointError> {
    let path = dir.join(CONFIG);
    let config: TokenizerConfig = read_json(&path)?;
    config.validate().map_err(|e| CheckpointError::file(&path, e))?;
    Ok(config)
}

pub fn from_tensors(
    config: &TokenizerConfig,
    tensors: HashMap<String, Tensor>,
    path: &Path,
    device: &Device,
) -> Result<VideoTokenizer, CheckpointError> {
    build_checked(tensors, path, device, |_| false, |vb| VideoTokenizer::new(config, vb))
}

/// Loads `dir/config.json` and `dir/model.safetensors`.
pub fn load(dir: &Path, device: &Device) -> Result<VideoTokenizer, CheckpointError> {
    if !dir.is_dir() {
        return Err(CheckpointError::file(dir, "not a tokenizer checkpoint directory"));
    }
    let config = read_config(dir)?;
    let path = dir.join(WEIGHTS);
    from_tensors(&config, read_tensors(&path, device)?, &path, device)
}

pub fn save(dir: &Path, config: &TokenizerConfig, weights: &HashMap<String, Tensor>) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(|e| CheckpointError::file(dir, e))?;
    write_tensors(weights, &dir.join(WEIGHTS))?;
    write_json(config, &dir.join(CONFIG))
}

pub fn read_eval(dir: &Path) -> Result<EvalReport, CheckpointError> {
    read_json(&dir.join(EVAL))
}

pub fn write_eval(dir: &Path, report: &EvalReport) -> Result<(), CheckpointError> {
    write_json(report, &dir.join(EVAL))
}
