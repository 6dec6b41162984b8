//! The diffusion-based imaginative coordination policy (POLICY.md) in
//! candle: an ACT/DETR-style observation encoder, a joint denoising decoder
//! over action and video-token queries, DDIM sampling, training and
//! checkpoints whose tensor names match the public implementation.

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod diffusion;
pub mod imagination;
pub mod inference;
pub mod masks;
pub mod model;
pub mod nn;
pub mod optim;
pub mod positions;
pub mod preprocess;
pub mod replicas;
pub mod stats;
pub mod train;
pub mod transformer;

pub use checkpoint::CheckpointError;
pub use config::{AttentionMask, BackboneNorm, PolicyConfig, Precision};
pub use inference::{Noise, Observation, Policy, Prediction};
pub use stats::NormStats;
pub use train::{Trainer, TrainingEpisode};
