//! Training: chunk sampling with RandomShift, the joint diffusion loss
//! (L1 on actions + w·MSE on video tokens, padded entries zeroed), AdamW with
//! a separate backbone learning rate, cosine schedule with warm-up, resume.
//! A step splits its batch over the threads ([`super::replicas`]).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::backbone;
use super::checkpoint::{self, CheckpointError, TrainingState};
use super::config::{BackboneNorm, PolicyConfig};
use super::diffusion::NoiseSchedule;
use super::inference::Policy;
use super::masks;
use super::model::ImaginationModel;
use super::optim::{learning_rate, AdamW};
use super::preprocess::shifted_chw;
use super::replicas::Replicas;
use super::stats::NormStats;
use crate::kernels::with_dropout_seed;
use crate::seeded::standard_normal;

/// One episode in memory, images already at the policy's resolution.
#[derive(Debug, Clone, Default)]
pub struct TrainingEpisode {
    pub states: Vec<Vec<f32>>,
    pub actions: Vec<Vec<f32>>,
    /// Per camera (the config's order), per frame: RGB, height × width × 3.
    pub images: Vec<Vec<Vec<u8>>>,
    pub tokens: Option<EpisodeTokens>,
}

impl TrainingEpisode {
    pub fn len(&self) -> usize {
        self.states.len()
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }
}

/// Video-token targets per start frame, from a token cache.
#[derive(Debug, Clone, Default)]
pub struct EpisodeTokens {
    /// Per frame: `video tokens × token_dim` codes of the future latents.
    pub codes: Vec<Vec<f32>>,
    /// Per frame and predicted latent frame: false when its source frame is past the end.
    pub valid: Vec<Vec<bool>>,
}

/// A training batch, normalised, with its noise and diffusion steps.
#[derive(Debug, Clone)]
pub struct Batch {
    pub images: Tensor,
    pub qpos: Tensor,
    pub actions: Tensor,
    pub action_pad: Vec<Vec<bool>>,
    pub tokens: Option<Tensor>,
    pub token_valid: Option<Tensor>,
    pub steps: Vec<usize>,
    pub action_noise: Tensor,
    pub token_noise: Option<Tensor>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    pub step: usize,
    pub loss: f32,
    pub action_l1: f32,
    pub token_mse: f32,
    pub lr: f64,
}

pub struct Trainer {
    pub config: PolicyConfig,
    pub stats: NormStats,
    varmap: VarMap,
    model: ImaginationModel,
    schedule: NoiseSchedule,
    main: AdamW,
    backbone: AdamW,
    pub step: usize,
    seed: u64,
    rng: StdRng,
    /// Where the batch is split over threads: one part per rayon thread.
    replicas: Option<Replicas>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The samples `range` of this batch.
    pub(crate) fn part(&self, range: std::ops::Range<usize>) -> Result<Batch> {
        let narrow = |t: &Tensor| t.narrow(0, range.start, range.len());
        Ok(Batch {
            images: narrow(&self.images)?,
            qpos: narrow(&self.qpos)?,
            actions: narrow(&self.actions)?,
            action_pad: self.action_pad[range.clone()].to_vec(),
            tokens: self.tokens.as_ref().map(narrow).transpose()?,
            token_valid: self.token_valid.as_ref().map(narrow).transpose()?,
            steps: self.steps[range.clone()].to_vec(),
            action_noise: narrow(&self.action_noise)?,
            token_noise: self.token_noise.as_ref().map(narrow).transpose()?,
        })
    }
}

impl Trainer {
    /// A freshly initialised model.
    pub fn new(config: PolicyConfig, stats: NormStats, device: &Device, seed: u64) -> Result<Self> {
        let varmap = VarMap::new();
        let model = ImaginationModel::new(&config, crate::seeded::var_builder(&varmap, seed, DType::F32, device))?;
        let (backbone_params, main_params) = split_params(&varmap, config.backbone_norm);
        let t = &config.train;
        let replicas = match rayon::current_num_threads() {
            n if n > 1 && t.batch_size > 1 => Some(Replicas::new(n.min(t.batch_size))?),
            _ => None,
        };
        Ok(Self {
            main: AdamW::new(main_params, t.lr, t.weight_decay)?,
            backbone: AdamW::new(backbone_params, t.lr_backbone, t.weight_decay)?,
            schedule: NoiseSchedule::squaredcos_cap_v2(config.diffusion.train_steps),
            config,
            stats,
            varmap,
            model,
            step: 0,
            seed,
            rng: StdRng::seed_from_u64(seed),
            replicas,
        })
    }

    /// Continues from a checkpoint written by [`Trainer::save`]: weights,
    /// optimiser moments, step and sampling seed.
    pub fn resume(dir: &Path, device: &Device) -> std::result::Result<Self, CheckpointError> {
        let (mut trainer, state) = Self::from_weights(dir, device)?;
        let opt_path = dir.join(checkpoint::OPTIMIZER);
        let moments = checkpoint::read_tensors(&opt_path, device)?;
        let split = |prefix: &str| -> HashMap<String, Tensor> {
            moments.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_string(), v.clone()))).collect()
        };
        let file = |e: super::optim::StateError| CheckpointError::file(&opt_path, e);
        trainer.main.load_state(&split("main."), state.main_steps.unwrap_or(state.step)).map_err(file)?;
        trainer.backbone.load_state(&split("backbone."), state.backbone_steps).map_err(file)?;
        Ok(trainer)
    }

    /// Continues a run whose optimiser moments are lost (a shipped checkpoint
    /// keeps weights only): the checkpoint's weights, configuration,
    /// statistics and step, so that one learning-rate schedule still spans
    /// the run, with fresh moments (AdamW's bias correction starts over with them).
    pub fn warm_start(dir: &Path, device: &Device) -> std::result::Result<Self, CheckpointError> {
        Self::from_weights(dir, device).map(|(trainer, _)| trainer)
    }

    fn from_weights(dir: &Path, device: &Device) -> std::result::Result<(Self, TrainingState), CheckpointError> {
        let config = checkpoint::read_config(dir)?;
        let stats = checkpoint::read_stats(dir, &config)?;
        let state: TrainingState = checkpoint::read_json(&dir.join(checkpoint::TRAINING))?;
        let weights_path = dir.join(checkpoint::WEIGHTS);
        let tensors = checkpoint::read_tensors(&weights_path, device)?;
        // Checks every name and shape before anything is overwritten.
        checkpoint::model_from_tensors(&config, tensors.clone(), &weights_path, device)?;
        let candle = |e: candle_core::Error| CheckpointError::file(dir, e);
        let mut trainer = Trainer::new(config, stats, device, state.seed ^ state.step as u64).map_err(candle)?;
        for (name, var) in trainer.varmap.data().lock().unwrap().iter() {
            if let Some(t) = tensors.get(name) {
                // A half-precision shipped checkpoint trains on in f32.
                var.set(&t.to_dtype(DType::F32).map_err(candle)?).map_err(candle)?;
            }
        }
        trainer.step = state.step;
        trainer.seed = state.seed;
        Ok((trainer, state))
    }

    pub fn device(&self) -> &Device {
        self.model.device()
    }

    pub fn parameter_count(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Samples a batch: an episode and a chunk start uniformly, actions past
    /// the end padded, one RandomShift per sample, one diffusion step per sample.
    pub fn sample_batch(&mut self, episodes: &[TrainingEpisode]) -> Result<Batch> {
        let c = &self.config;
        let uses_tokens = c.train.token_loss_weight > 0.0;
        let (h, w) = (c.image_height, c.image_width);
        let b = c.train.batch_size;
        let mut images = Vec::with_capacity(b * c.cameras.len() * 3 * h * w);
        let (mut qpos, mut actions, mut pads, mut tokens, mut token_valid) = (vec![], vec![], vec![], vec![], vec![]);
        let mut steps = Vec::with_capacity(b);
        for _ in 0..b {
            let episode = &episodes[self.rng.random_range(0..episodes.len())];
            let t = self.rng.random_range(0..episode.len());
            let (py, px) = c.train.shift_pad;
            let dy = self.rng.random_range(-(py as i64)..=py as i64);
            let dx = self.rng.random_range(-(px as i64)..=px as i64);
            for camera in &episode.images {
                shifted_chw(&camera[t], h, w, dy, dx, &mut images);
            }
            // Drawn only when enabled, so that runs without it sample as before.
            let drop_state = c.train.state_dropout > 0.0 && self.rng.random_bool(c.train.state_dropout.min(1.0));
            if drop_state {
                // The mean state, normalised.
                qpos.extend(std::iter::repeat_n(0f32, c.state_dim));
            } else {
                qpos.extend(self.stats.normalize_qpos(&episode.states[t]));
            }
            let mut pad = Vec::with_capacity(c.chunk);
            for k in 0..c.chunk {
                match episode.actions.get(t + k) {
                    Some(a) => {
                        actions.extend(self.stats.normalize_action(a));
                        pad.push(false);
                    }
                    None => {
                        actions.extend(std::iter::repeat_n(0f32, c.action_dim));
                        pad.push(true);
                    }
                }
            }
            pads.push(pad);
            if uses_tokens {
                let cache = episode.tokens.as_ref().expect("checked by `train`");
                tokens.extend(self.stats.normalize_tokens(&cache.codes[t]));
                for &valid in &cache.valid[t] {
                    let v = if valid { 1f32 } else { 0.0 };
                    token_valid.extend(std::iter::repeat_n(v, c.tokens_per_latent_frame()));
                }
            }
            steps.push(self.rng.random_range(0..self.schedule.train_steps()));
        }
        let dev = self.model.device().clone();
        let images = Tensor::from_vec(images, (b, c.cameras.len(), 3, h, w), &dev)?;
        let (tokens, token_valid, token_noise) = if uses_tokens {
            let v = c.video_tokens();
            (
                Some(Tensor::from_vec(tokens, (b, v, c.token_dim()), &dev)?),
                Some(Tensor::from_vec(token_valid, (b, v, 1), &dev)?),
                Some(standard_normal(&mut self.rng, (b, v, c.token_dim()), &dev)?),
            )
        } else {
            (None, None, None)
        };
        Ok(Batch {
            images,
            qpos: Tensor::from_vec(qpos, (b, c.state_dim), &dev)?,
            actions: Tensor::from_vec(actions, (b, c.chunk, c.action_dim), &dev)?,
            action_pad: pads,
            tokens,
            token_valid,
            steps,
            // From the trainer's generator, as the sampling is: a run is the same from one seed.
            action_noise: standard_normal(&mut self.rng, (b, c.chunk, c.action_dim), &dev)?,
            token_noise,
        })
    }

    /// `(total, action L1, token MSE)`; the means divide by all elements,
    /// padded ones included, as the public implementation does.
    pub fn loss(&self, batch: &Batch, train: bool) -> Result<(Tensor, f32, f32)> {
        let c = &self.config;
        let encoded = self.model.encode(&batch.images, &batch.qpos, train)?;
        let noisy_actions = self.schedule.add_noise(&batch.actions, &batch.action_noise, &batch.steps)?;
        let noisy_tokens = match (&batch.tokens, &batch.token_noise) {
            (Some(t), Some(n)) => Some(self.schedule.add_noise(t, n, &batch.steps)?),
            _ => None,
        };
        let mask = masks::additive(c, noisy_tokens.is_some(), Some(&batch.action_pad), self.device())?;
        let step = self.model.step_token(&batch.steps)?;
        let out = self.model.denoise(&encoded, &step, &noisy_actions, noisy_tokens.as_ref(), mask.as_ref(), train)?;
        let valid: Vec<f32> = batch.action_pad.iter().flatten().map(|&p| if p { 0.0 } else { 1.0 }).collect();
        let valid = Tensor::from_vec(valid, (batch.action_pad.len(), c.chunk, 1), self.device())?;
        let l1 = (out.actions - &batch.actions)?.abs()?.broadcast_mul(&valid)?.mean_all()?;
        let mut total = l1.clone();
        let mut mse_value = 0.0;
        if let (Some(pred), Some(target), Some(tv)) = (&out.tokens, &batch.tokens, &batch.token_valid) {
            let mse = (pred - target)?.sqr()?.broadcast_mul(tv)?.mean_all()?;
            mse_value = mse.to_scalar::<f32>()?;
            total = (total + (mse * c.train.token_loss_weight)?)?;
        }
        Ok((total, l1.to_scalar::<f32>()?, mse_value))
    }

    /// One optimiser step on `batch`.
    pub fn train_step(&mut self, batch: &Batch) -> Result<StepReport> {
        let t = &self.config.train;
        let total_steps = t.steps.max(self.step + 1);
        let lr = learning_rate(t.lr, self.step, t.warmup_steps, total_steps);
        self.main.lr = lr;
        self.backbone.lr = learning_rate(t.lr_backbone, self.step, t.warmup_steps, total_steps);
        // Dropout's masks follow from the training seed and the step, so a
        // run (and one resumed from its checkpoint) is the same every time.
        let seed = self.seed ^ (self.step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let (loss, l1, mse, grads) = match &self.replicas {
            Some(replicas) if batch.len() > 1 => {
                let r = replicas.step(batch, seed, |part| self.loss(part, true))?;
                (r.loss, r.action_l1, r.token_mse, r.grads)
            }
            _ => {
                let (loss, l1, mse) = with_dropout_seed(seed, || self.loss(batch, true))?;
                let grads = loss.backward()?;
                (loss, l1, mse, grads)
            }
        };
        self.main.step(&grads)?;
        self.backbone.step(&grads)?;
        self.step += 1;
        Ok(StepReport { step: self.step, loss: loss.to_scalar::<f32>()?, action_l1: l1, token_mse: mse, lr })
    }

    pub fn weights(&self) -> HashMap<String, Tensor> {
        self.varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
    }

    /// Writes a checkpoint that [`Policy::load`] and [`Trainer::resume`] read.
    pub fn save(&self, dir: &Path, last_loss: Option<f64>) -> std::result::Result<(), CheckpointError> {
        checkpoint::save(dir, &self.config, &self.stats, &self.weights())?;
        let mut moments = HashMap::new();
        for (prefix, opt) in [("main.", &self.main), ("backbone.", &self.backbone)] {
            moments.extend(opt.state().into_iter().map(|(k, v)| (format!("{prefix}{k}"), v)));
        }
        checkpoint::write_tensors(&moments, &dir.join(checkpoint::OPTIMIZER))?;
        let state = TrainingState {
            step: self.step,
            main_steps: Some(self.main.steps),
            backbone_steps: self.backbone.steps,
            seed: self.seed,
            last_loss,
        };
        checkpoint::write_json(&state, &dir.join(checkpoint::TRAINING))
    }

    /// The current weights as an inference policy (shares no variables).
    pub fn policy(&self) -> Result<Policy> {
        let tensors: HashMap<String, Tensor> =
            self.weights().into_iter().map(|(k, v)| Ok((k, v.detach().copy()?))).collect::<Result<_>>()?;
        let model = ImaginationModel::new(&self.config, VarBuilder::from_tensors(tensors, DType::F32, self.device()))?;
        Policy::new(model, self.stats.clone())
    }
}

type Params = Vec<(String, Var)>;

/// (backbone convolutions, everything else); frozen BatchNorm buffers are in neither.
fn split_params(varmap: &VarMap, norm: BackboneNorm) -> (Params, Params) {
    let mut all: Vec<(String, Var)> =
        varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    let (backbone, main): (Vec<_>, Vec<_>) = all
        .into_iter()
        .filter(|(name, _)| !backbone::is_frozen(name, norm))
        .partition(|(name, _)| name.contains(".backbones."));
    (backbone, main)
}
