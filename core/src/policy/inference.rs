//! `Policy`: a loaded checkpoint that turns observations into action chunks
//! (`predict`) or into action chunks and future video codes (`imagine`).
//! The observation is encoded once; the 10 DDIM steps run the decoder only.

use std::path::Path;

use candle_core::{Device, Result, Tensor};

use super::checkpoint::{self, CheckpointError};
use super::config::{AttentionMask, PolicyConfig, Precision};
use super::diffusion::{Ddim, NoiseSchedule};
use super::masks;
use super::model::{EncodedObservation, FrozenModel, ImaginationModel, StepToken};
use super::stats::NormStats;

/// A batch of observations: `images` `[B, cameras, 3, H, W]` in [0, 1],
/// `qpos` `[B, state_dim]` in raw units.
#[derive(Debug, Clone)]
pub struct Observation {
    pub images: Tensor,
    pub qpos: Tensor,
}

/// Optional initial samples; drawn from N(0, 1) when absent.
#[derive(Debug, Clone, Default)]
pub struct Noise {
    pub actions: Option<Tensor>,
    pub tokens: Option<Tensor>,
}

#[derive(Debug, Clone)]
pub struct Prediction {
    /// `[B, chunk, action_dim]`, raw units.
    pub actions: Tensor,
    /// The sampler's result in [-1, 1].
    pub actions_normalized: Tensor,
    /// `[B, video tokens, token_dim]`: predicted codes (`imagine` only).
    pub tokens: Option<Tensor>,
}

pub struct Policy {
    pub config: PolicyConfig,
    pub stats: NormStats,
    pub model: FrozenModel,
    ddim: Ddim,
    /// The step token of each of the sampler's timesteps, in their order.
    step_tokens: Vec<StepToken>,
}

impl Policy {
    pub fn new(model: ImaginationModel, stats: NormStats) -> Result<Self> {
        let model = model.freeze()?;
        let config = model.config.clone();
        let schedule = NoiseSchedule::squaredcos_cap_v2(config.diffusion.train_steps);
        let ddim = Ddim::new(schedule, config.diffusion.inference_steps);
        let step_tokens = ddim.timesteps.iter().map(|&t| model.step_token(&[t])).collect::<Result<_>>()?;
        Ok(Self { config, stats, model, ddim, step_tokens })
    }

    /// Loads a checkpoint directory (see [`checkpoint`]), its products in
    /// the precision its `config.json` names (f32 when it names none).
    pub fn load(dir: &Path, device: &Device) -> std::result::Result<Self, CheckpointError> {
        Self::load_in(dir, device, None)
    }

    /// As [`Self::load`], in `precision` instead of the checkpoint's when
    /// given. Where this CPU cannot compute in it, f32 runs (with a warning);
    /// `self.model.precision` says which ran.
    pub fn load_in(
        dir: &Path,
        device: &Device,
        precision: Option<Precision>,
    ) -> std::result::Result<Self, CheckpointError> {
        let mut config = checkpoint::read_config(dir)?;
        if let Some(p) = precision {
            config.precision = p;
        }
        if config.precision.effective() != config.precision {
            tracing::warn!(
                "{}: {} products asked for, but this CPU has no AVX512-BF16; running f32",
                dir.display(),
                config.precision.name()
            );
        }
        let stats = checkpoint::read_stats(dir, &config)?;
        let path = dir.join(checkpoint::WEIGHTS);
        let tensors = checkpoint::read_tensors(&path, device)?;
        let model = checkpoint::model_from_tensors(&config, tensors, &path, device)?;
        Self::new(model, stats).map_err(|e| CheckpointError::file(&path, e))
    }

    pub fn device(&self) -> &Device {
        self.model.device()
    }

    fn normalized_qpos(&self, qpos: &Tensor) -> Result<Tensor> {
        let mean = Tensor::new(self.stats.qpos_mean.as_slice(), qpos.device())?;
        let std = Tensor::new(self.stats.qpos_std.as_slice(), qpos.device())?;
        qpos.broadcast_sub(&mean)?.broadcast_div(&std)
    }

    pub fn encode(&self, obs: &Observation) -> Result<EncodedObservation> {
        self.model.encode(&obs.images, &self.normalized_qpos(&obs.qpos)?)
    }

    fn initial(&self, given: Option<&Tensor>, shape: &[usize]) -> Result<Tensor> {
        match given {
            Some(t) if t.dims() == shape => Ok(t.clone()),
            Some(t) => candle_core::bail!("noise is {:?}, expected {:?}", t.dims(), shape),
            None => Tensor::randn(0f32, 1f32, shape, self.device()),
        }
    }

    /// Runs the sampler from `obs`, encoded once (`encoded`) or, when it is
    /// `None`, re-encoded at every step as the public implementation does.
    fn sample(
        &self,
        obs: &Observation,
        encoded: Option<&EncodedObservation>,
        noise: &Noise,
        with_video: bool,
    ) -> Result<Prediction> {
        let c = &self.config;
        let b = obs.qpos.dim(0)?;
        let mut actions = self.initial(noise.actions.as_ref(), &[b, c.chunk, c.action_dim])?;
        let mut tokens = match with_video {
            true => Some(self.initial(noise.tokens.as_ref(), &[b, c.video_tokens(), c.token_dim()])?),
            false => None,
        };
        let mask = masks::additive(c, with_video, None, self.device())?;
        for (&t, step) in self.ddim.timesteps.iter().zip(&self.step_tokens) {
            let fresh;
            let memory = match encoded {
                Some(e) => e,
                None => {
                    fresh = self.encode(obs)?;
                    &fresh
                }
            };
            let out = self.model.denoise(memory, step, &actions, tokens.as_ref(), mask.as_ref())?;
            actions = self.ddim.step(&out.actions, &actions, t)?;
            if let (Some(x), Some(x0)) = (tokens.as_ref(), out.tokens.as_ref()) {
                tokens = Some(self.ddim.step(x0, x, t)?);
            }
        }
        let tokens = match tokens {
            Some(t) => Some(self.stats.denormalize_tokens(&t)?),
            None => None,
        };
        let raw = self.stats.denormalize_actions(&actions)?;
        Ok(Prediction { actions: raw, actions_normalized: actions, tokens })
    }

    /// An action chunk: the observation is encoded once and only the action
    /// queries are denoised. Under unidirectional, decoupled and causal
    /// attention this equals `imagine`'s actions for the same noise; under
    /// full attention the actions were trained beside the video queries, so
    /// the two differ and [`Policy::chunk_needs_video`] says so.
    pub fn predict(&self, obs: &Observation, noise: &Noise) -> Result<Prediction> {
        let encoded = self.encode(obs)?;
        self.predict_encoded(obs, &encoded, noise)
    }

    pub fn predict_encoded(
        &self,
        obs: &Observation,
        encoded: &EncodedObservation,
        noise: &Noise,
    ) -> Result<Prediction> {
        self.sample(obs, Some(encoded), noise, false)
    }

    /// Whether faithful actions need the video queries (full attention).
    pub fn chunk_needs_video(&self) -> bool {
        self.config.attention == AttentionMask::Full
    }

    /// Actions and future video codes, denoised jointly.
    pub fn imagine(&self, obs: &Observation, noise: &Noise) -> Result<Prediction> {
        let encoded = self.encode(obs)?;
        self.sample(obs, Some(&encoded), noise, true)
    }

    /// The public implementation's way: backbone and encoder re-run inside
    /// every denoising step (for the benchmark's comparison).
    pub fn predict_recomputing_encoder(&self, obs: &Observation, noise: &Noise) -> Result<Prediction> {
        self.sample(obs, None, noise, false)
    }
}
