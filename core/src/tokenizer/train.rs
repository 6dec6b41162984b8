//! Training a tokenizer from recorded frames: random clips of `1 + 4k`
//! frames (the policy's stride between them), random crops, an L1 + MSE
//! reconstruction loss through the straight-through FSQ, AdamW with a
//! cosine schedule. No pretrained perceptual network is involved.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::checkpoint::{self, EvalReport, TrainingState};
use super::config::TokenizerConfig;
use super::metrics::{self, FrameScore};
use super::model::VideoTokenizer;
use super::patching::{frames_to_tensor, tensor_to_frames};
use crate::policy::optim::{learning_rate, AdamW};
use crate::weights::{read_json, read_tensors, write_json, write_tensors, CheckpointError};

/// One camera's frames of one episode, interleaved RGB8.
#[derive(Debug, Clone)]
pub struct EpisodeFrames {
    pub height: usize,
    pub width: usize,
    pub frames: Vec<Vec<u8>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainOptions {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_steps: usize,
    /// Frames per clip (1 + 4k) and the stride between them in the episode.
    pub clip_frames: usize,
    pub frame_stride: usize,
    /// Random crop (rows, columns); frames smaller than this are used whole.
    pub crop: (usize, usize),
    /// Weight of the MSE term beside the L1 term.
    pub mse_weight: f64,
    /// Extra loss weight on the moving pixels (those that differ from the
    /// training frames' mean frame, as [`metrics`] counts them): a pixel
    /// weighs `1 + moving_weight`. The scene is mostly still table; without
    /// it the loss barely notices a decoder that drops the cube. 0: off.
    #[serde(default)]
    pub moving_weight: f64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            steps: 2000,
            batch_size: 4,
            lr: 1e-3,
            weight_decay: 1e-4,
            warmup_steps: 50,
            clip_frames: 9,
            frame_stride: 5,
            crop: (96, 128),
            mse_weight: 1.0,
            moving_weight: 0.0,
        }
    }
}

pub struct TokenizerTrainer {
    pub config: TokenizerConfig,
    pub options: TrainOptions,
    varmap: VarMap,
    model: VideoTokenizer,
    opt: AdamW,
    pub step: usize,
    seed: u64,
    rng: StdRng,
    /// The training frames' mean frame (rows, columns, RGB8), for `moving_weight`.
    reference: Option<(usize, usize, Vec<u8>)>,
}

/// Clips `[B, frames, 3, h, w]` in [-1, 1] and, when moving pixels are
/// weighted, each pixel's loss weight `[B, frames, 1, h, w]`.
pub struct TokenizerBatch {
    pub clips: Tensor,
    pub weights: Option<Tensor>,
}

const OPTIONS: &str = "train_options.json";

impl TokenizerTrainer {
    pub fn new(config: TokenizerConfig, options: TrainOptions, device: &Device, seed: u64) -> Result<Self> {
        let varmap = VarMap::new();
        let model = VideoTokenizer::new(&config, crate::seeded::var_builder(&varmap, seed, DType::F32, device))?;
        let params: Vec<(String, Var)> =
            varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        let opt = AdamW::new(params, options.lr, options.weight_decay)?;
        Ok(Self {
            config,
            options,
            varmap,
            model,
            opt,
            step: 0,
            seed,
            rng: StdRng::seed_from_u64(seed),
            reference: None,
        })
    }

    /// Starts from the weights of the checkpoint in `dir` (any tokenizer
    /// checkpoint, a converted public one included) with a fresh optimiser
    /// and schedule: fine-tuning. The checkpoint's config is the model's.
    pub fn fine_tune(
        dir: &Path,
        options: TrainOptions,
        device: &Device,
        seed: u64,
    ) -> std::result::Result<Self, CheckpointError> {
        let config = checkpoint::read_config(dir)?;
        Self::with_weights(dir, config, options, device, seed)
    }

    fn with_weights(
        dir: &Path,
        config: TokenizerConfig,
        options: TrainOptions,
        device: &Device,
        seed: u64,
    ) -> std::result::Result<Self, CheckpointError> {
        let path = dir.join(checkpoint::WEIGHTS);
        let tensors = read_tensors(&path, device)?;
        checkpoint::from_tensors(&config, tensors.clone(), &path, device)?;
        let candle = |e: candle_core::Error| CheckpointError::file(dir, e);
        let t = Self::new(config, options, device, seed).map_err(candle)?;
        for (name, var) in t.varmap.data().lock().unwrap().iter() {
            if let Some(w) = tensors.get(name) {
                var.set(w).map_err(candle)?;
            }
        }
        Ok(t)
    }

    /// Continues from a checkpoint written by [`TokenizerTrainer::save`].
    pub fn resume(dir: &Path, steps: Option<usize>, device: &Device) -> std::result::Result<Self, CheckpointError> {
        let config = checkpoint::read_config(dir)?;
        let state: TrainingState = read_json(&dir.join(checkpoint::TRAINING))?;
        let mut options: TrainOptions = read_json(&dir.join(OPTIONS))?;
        if let Some(s) = steps {
            options.steps = s;
        }
        let mut t = Self::with_weights(dir, config, options, device, state.seed ^ state.step as u64)?;
        let opt_path = dir.join(checkpoint::OPTIMIZER);
        let moments = read_tensors(&opt_path, device)?;
        t.opt.load_state(&moments, state.step).map_err(|e| CheckpointError::file(&opt_path, e))?;
        t.step = state.step;
        t.seed = state.seed;
        Ok(t)
    }

    pub fn tokenizer(&self) -> &VideoTokenizer {
        &self.model
    }

    pub fn parameter_count(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// A batch of random clips and crops.
    pub fn sample_batch(&mut self, episodes: &[EpisodeFrames], device: &Device) -> Result<TokenizerBatch> {
        let usable: Vec<&EpisodeFrames> = episodes.iter().filter(|e| !e.frames.is_empty()).collect();
        if usable.is_empty() {
            candle_core::bail!("no episode has frames");
        }
        if self.options.moving_weight > 0.0 && self.reference.is_none() {
            let (h, w) = (usable[0].height, usable[0].width);
            let all = usable.iter().filter(|e| (e.height, e.width) == (h, w)).flat_map(|e| e.frames.iter());
            self.reference = metrics::mean_frame(all.map(|f| f.as_slice())).map(|m| (h, w, m));
        }
        let o = &self.options;
        let span = (o.clip_frames - 1) * o.frame_stride + 1;
        let mut clips = Vec::with_capacity(o.batch_size);
        let mut weights = Vec::with_capacity(o.batch_size);
        for _ in 0..o.batch_size {
            let e = usable[self.rng.random_range(0..usable.len())];
            let (ch, cw) = crop_size(e, o.crop, self.config.spatial_compression);
            // Clips that would run past the end repeat the last frame, as at inference.
            let start = self.rng.random_range(0..e.frames.len().saturating_sub(span / 2).max(1));
            let (y, x) = (self.rng.random_range(0..=e.height - ch), self.rng.random_range(0..=e.width - cw));
            let frames: Vec<Vec<u8>> = (0..o.clip_frames)
                .map(|i| crop(&e.frames[(start + i * o.frame_stride).min(e.frames.len() - 1)], e.width, y, x, ch, cw))
                .collect();
            let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
            clips.push(frames_to_tensor(&refs, ch, cw, device)?);
            if let Some((_, rw, mean)) = self.reference.as_ref().filter(|r| (r.0, r.1) == (e.height, e.width)) {
                let mean = crop(mean, *rw, y, x, ch, cw);
                let extra = o.moving_weight as f32;
                let w: Vec<f32> = frames
                    .iter()
                    .flat_map(|f| f.chunks_exact(3).zip(mean.chunks_exact(3)))
                    .map(|(p, m)| {
                        let moving = p.iter().zip(m).any(|(a, b)| a.abs_diff(*b) > metrics::MOVING_THRESHOLD);
                        1.0 + if moving { extra } else { 0.0 }
                    })
                    .collect();
                weights.push(Tensor::from_vec(w, (1, o.clip_frames, 1, ch, cw), device)?);
            }
        }
        let clips = Tensor::cat(&clips, 0)?;
        // Every clip weighted or none (a frame of another size has no reference).
        let weights = match weights.len() == o.batch_size && o.moving_weight > 0.0 {
            true => Some(Tensor::cat(&weights, 0)?),
            false => None,
        };
        Ok(TokenizerBatch { clips, weights })
    }

    /// One optimiser step; returns (loss, PSNR of the batch in dB).
    pub fn train_step(&mut self, batch: &TokenizerBatch) -> Result<(f32, f64)> {
        let o = &self.options;
        self.opt.lr = learning_rate(o.lr, self.step, o.warmup_steps, o.steps);
        let recon = self.model.reconstruct(&batch.clips, true)?;
        let err = (&recon - &batch.clips)?;
        let sq = err.sqr()?;
        let mse = sq.mean_all()?;
        let loss = match &batch.weights {
            // Weighted means, normalised by the mean weight: the loss keeps its scale.
            Some(w) => {
                let norm = w.mean_all()?;
                let l1 = err.abs()?.broadcast_mul(w)?.mean_all()?.broadcast_div(&norm)?;
                let l2 = sq.broadcast_mul(w)?.mean_all()?.broadcast_div(&norm)?;
                (l1 + (l2 * o.mse_weight)?)?
            }
            None => (err.abs()?.mean_all()? + (&mse * o.mse_weight)?)?,
        };
        let grads = loss.backward()?;
        self.opt.step(&grads)?;
        self.step += 1;
        Ok((loss.to_scalar::<f32>()?, metrics::psnr_from_mse(mse.to_scalar::<f32>()? as f64)))
    }

    pub fn weights(&self) -> HashMap<String, Tensor> {
        self.varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
    }

    pub fn save(&self, dir: &Path, last_loss: Option<f64>) -> std::result::Result<(), CheckpointError> {
        checkpoint::save(dir, &self.config, &self.weights())?;
        write_tensors(&self.opt.state(), &dir.join(checkpoint::OPTIMIZER))?;
        write_json(&self.options, &dir.join(OPTIONS))?;
        let o = &self.options;
        let state =
            TrainingState { step: self.step, seed: self.seed, clip: (o.clip_frames, o.crop.0, o.crop.1), last_loss };
        write_json(&state, &dir.join(checkpoint::TRAINING))
    }
}

/// The crop actually taken from `e`: at most `want`, a multiple of `multiple`.
fn crop_size(e: &EpisodeFrames, want: (usize, usize), multiple: usize) -> (usize, usize) {
    let fit = |n: usize, w: usize| (n.min(w) / multiple) * multiple;
    (fit(e.height, want.0), fit(e.width, want.1))
}

fn crop(frame: &[u8], width: usize, y: usize, x: usize, h: usize, w: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(h * w * 3);
    for row in y..y + h {
        out.extend_from_slice(&frame[(row * width + x) * 3..(row * width + x + w) * 3]);
    }
    out
}

/// The frame indices of a clip starting at `start`, clamped at the end, and
/// which of its latent frames have their newest source frame inside the episode.
pub fn clip_indices(
    start: usize,
    len: usize,
    config: &TokenizerConfig,
    clip_frames: usize,
    stride: usize,
) -> (Vec<usize>, Vec<bool>) {
    let idx: Vec<usize> = (0..clip_frames).map(|i| start + i * stride).collect();
    let latents = config.latent_frames(clip_frames).unwrap_or(1);
    let t = config.temporal_compression;
    let valid = (0..latents).map(|k| idx[k * t] < len).collect();
    (idx.into_iter().map(|i| i.min(len - 1)).collect(), valid)
}

/// Reconstruction PSNR over whole frames of `episodes` (clips of
/// `clip_frames` frames at `stride`, side by side until `max_clips`), and the
/// mean-frame baseline over the same frames.
pub fn evaluate(
    tokenizer: &VideoTokenizer,
    episodes: &[EpisodeFrames],
    clip_frames: usize,
    stride: usize,
    max_clips: usize,
    device: &Device,
) -> Result<EvalReport> {
    let c = &tokenizer.config;
    let mut sq_err = 0f64;
    let mut count = 0usize;
    let mut frames_total = 0usize;
    let mut frames_seen: Vec<Tensor> = Vec::new();
    // RGB8 originals and reconstructions, for the moving-pixel and cube scores.
    let mut originals: Vec<Vec<u8>> = Vec::new();
    let mut decoded: Vec<Vec<u8>> = Vec::new();
    let span = (clip_frames - 1) * stride + 1;
    let mut clips = 0;
    'outer: for e in episodes {
        let (h, w) = (
            (e.height / c.spatial_compression) * c.spatial_compression,
            (e.width / c.spatial_compression) * c.spatial_compression,
        );
        let mut start = 0;
        while start + span <= e.frames.len() {
            if clips == max_clips {
                break 'outer;
            }
            let frames: Vec<Vec<u8>> =
                (0..clip_frames).map(|i| crop(&e.frames[start + i * stride], e.width, 0, 0, h, w)).collect();
            let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
            let x = frames_to_tensor(&refs, h, w, device)?;
            let recon = tokenizer.decode(&tokenizer.encode(&x)?)?.clamp(-1f32, 1f32)?;
            sq_err += (&recon - &x)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            count += x.elem_count();
            decoded.extend(tensor_to_frames(&recon.squeeze(0)?)?);
            originals.extend(frames);
            frames_seen.push(x.squeeze(0)?);
            clips += 1;
            frames_total += clip_frames;
            start += span;
        }
    }
    if count == 0 {
        candle_core::bail!("no held-out episode has the {span} frames one clip spans");
    }
    // The baseline needs one frame size: frames of other sizes are left out of it.
    let shape = frames_seen[0].dims()[1..].to_vec();
    let same: Vec<Tensor> = frames_seen.iter().filter(|f| f.dims()[1..] == shape[..]).cloned().collect();
    let all = Tensor::cat(&same, 0)?;
    let mean = all.mean_keepdim(0)?;
    let base_mse = all.broadcast_sub(&mean)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
    let mean_rgb = metrics::mean_frame(originals.iter().map(|f| f.as_slice())).expect("frames were scored");
    let (mut recon_score, mut mean_score) = (FrameScore::default(), FrameScore::default());
    for (want, got) in originals.iter().zip(&decoded).filter(|(w, _)| w.len() == mean_rgb.len()) {
        recon_score.add(got, want, &mean_rgb);
        mean_score.add(&mean_rgb, want, &mean_rgb);
    }
    let scored = originals.iter().filter(|w| w.len() == mean_rgb.len()).count().max(1);
    Ok(EvalReport {
        psnr_db: metrics::psnr_from_mse(sq_err / count as f64),
        baseline_psnr_db: metrics::psnr_from_mse(base_mse),
        frames: frames_total,
        moving_psnr_db: recon_score.moving_psnr_db(),
        baseline_moving_psnr_db: mean_score.moving_psnr_db(),
        moving_fraction: Some(recon_score.moving_fraction()),
        cube_pixels_per_frame: Some(recon_score.red as f64 / scored as f64),
        cube_kept: recon_score.cube_kept(),
    })
}
