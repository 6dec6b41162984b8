//! The network: an ACT/DETR-style observation encoder and a joint denoising
//! decoder over action queries and video-token queries. Weight names follow
//! the public implementation's state dict (`model.…`).
//!
//! [`ImaginationModel`] trains; [`ImaginationModel::freeze`] turns it into
//! the [`FrozenModel`] inference runs, with the backbone's BatchNorm folded
//! and the transformer's weights packed. Both share [`Embeddings`], the
//! parts around the backbone and the transformer layers.

use candle_core::{Device, Module, ModuleT, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::backbone::{FrozenResNet18, ResNet18};
use super::config::PolicyConfig;
use super::nn::{linear, LayerNorm, Linear, Mlp, Pointwise};
use super::positions;
use super::transformer::{DecoderLayer, EncoderLayer, FrozenDecoderLayer, FrozenEncoderLayer, KeyValues};
use crate::kernels::Precision;

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Size of ACT's (disabled) CVAE latent; the latent token is `latent_out_proj(0)`.
const LATENT_DIM: usize = 32;

/// The observation, encoded once per chunk: per decoder layer, the
/// cross-attention keys and values of the 2 + image tokens. Only the
/// diffusion-step token changes between denoising steps.
#[derive(Debug, Clone)]
pub struct EncodedObservation {
    pub memory: Tensor,
    pub cross: Vec<KeyValues>,
}

/// The diffusion-step token's cross-attention keys and values, per decoder
/// layer, `[B|1, 1, d]`. It depends on the step alone, so inference makes
/// one per DDIM step up front ([`super::Policy`]).
#[derive(Debug, Clone)]
pub struct StepToken {
    pub cross: Vec<KeyValues>,
}

/// Output of one denoising pass: the model's estimate of the clean sample.
#[derive(Debug, Clone)]
pub struct Denoised {
    pub actions: Tensor,
    pub tokens: Option<Tensor>,
}

/// Everything outside the backbone and the transformer layers: input
/// projections, learned embeddings, positions and output heads.
#[derive(Debug, Clone)]
struct Embeddings {
    config: PolicyConfig,
    input_proj: Pointwise,
    input_proj_robot_state: Linear,
    latent_token: Tensor,
    additional_pos_embed: Tensor,
    denoise_step_pos_embed: Tensor,
    query_embed: Tensor,
    decoder_norm: LayerNorm,
    time_embed: Mlp,
    action_embed: Mlp,
    token_embed: Mlp,
    action_head: Linear,
    token_head: Mlp,
    image_pos: Tensor,
    video_pos: Tensor,
    mean: Tensor,
    std: Tensor,
}

impl Embeddings {
    fn new(c: &PolicyConfig, m: &VarBuilder) -> Result<Self> {
        let d = c.hidden_dim;
        let device = m.device().clone();
        let t = m.pp("transformer");
        let embedding = |n: usize, name: &str| {
            m.get_with_hints((n, d), &format!("{name}.weight"), Init::Randn { mean: 0.0, stdev: 1.0 })
        };
        let latent_out_proj = linear(LATENT_DIM, d, m.pp("latent_out_proj"))?;
        let (fh, fw) = c.feature_size();
        let one_camera = positions::sine_2d(fh, fw, d, &device)?.reshape((fh, fw, d))?;
        let image_pos = Tensor::cat(&vec![&one_camera; c.cameras.len()], 1)?.reshape(((), d))?;
        let (gh, gw) = c.patch_grid();
        Ok(Self {
            config: c.clone(),
            input_proj: Pointwise::new(c.backbone_channels(), d, m.pp("input_proj"))?,
            input_proj_robot_state: linear(c.state_dim, d, m.pp("input_proj_robot_state"))?,
            latent_token: latent_out_proj.bias().clone(),
            additional_pos_embed: embedding(2, "additional_pos_embed")?,
            denoise_step_pos_embed: embedding(1, "denoise_step_pos_embed")?,
            query_embed: embedding(c.chunk, "query_embed")?,
            decoder_norm: LayerNorm::new(d, t.pp("decoder.norm"))?,
            time_embed: Mlp::new(d, d, d, t.pp("time_embed"))?,
            action_embed: Mlp::new(c.action_dim, d, d, t.pp("action_embed"))?,
            token_embed: Mlp::new(c.token_dim(), d, d, t.pp("token_embed"))?,
            action_head: linear(d, c.action_dim, m.pp("action_head"))?,
            token_head: Mlp::new(d, d, c.token_dim(), m.pp("token_head"))?,
            image_pos,
            video_pos: positions::video_tokens(c.latent_frames(), gh, gw, d, &device)?,
            mean: Tensor::new(&IMAGENET_MEAN, &device)?.reshape((1, 3, 1, 1))?,
            std: Tensor::new(&IMAGENET_STD, &device)?.reshape((1, 3, 1, 1))?,
        })
    }

    fn device(&self) -> &Device {
        self.mean.device()
    }

    /// The positions of the encoder's tokens (latent, proprioception, image), `[L, d]`.
    fn memory_positions(&self) -> Result<Tensor> {
        Tensor::cat(&[&self.additional_pos_embed, &self.image_pos], 0)
    }

    /// The positions of the action queries, alone (`predict`) and with the
    /// video queries (`imagine`).
    fn query_position_sets(&self) -> Result<[Tensor; 2]> {
        Ok([self.query_embed.clone(), Tensor::cat(&[&self.query_embed, &self.video_pos], 0)?])
    }

    /// `images` `[B, cameras, 3, H, W]` in [0, 1], checked against the
    /// config, ImageNet-normalised as `[B·cameras, 3, H, W]`.
    fn backbone_input(&self, images: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let (b, cams, _, h, w) = images.dims5()?;
        if cams != c.cameras.len() || h != c.image_height || w != c.image_width {
            candle_core::bail!(
                "images are {cams} × {h}×{w}; the policy expects {} camera(s) at {}×{}",
                c.cameras.len(),
                c.image_height,
                c.image_width
            );
        }
        images.reshape((b * cams, 3, h, w))?.broadcast_sub(&self.mean)?.broadcast_div(&self.std)
    }

    /// The encoder's input from the backbone's `features` `[B·cameras, C,
    /// fh, fw]` and the normalised `qpos` `[B, state_dim]`: latent,
    /// proprioception and image tokens, `[B, 2 + image tokens, d]`.
    fn memory_tokens(&self, features: &Tensor, qpos: &Tensor) -> Result<Tensor> {
        let features = self.input_proj.forward(features)?;
        let (b, cams) = (qpos.dim(0)?, self.config.cameras.len());
        let (_, d, fh, fw) = features.dims4()?;
        // [B·cams, d, fh, fw] → [B, fh, cams·fw, d]: cameras side by side.
        let image_tokens =
            features.reshape((b, cams, d, fh, fw))?.permute((0, 3, 1, 4, 2))?.reshape((b, fh * cams * fw, d))?;
        let latent = self.latent_token.reshape((1, 1, d))?.broadcast_as((b, 1, d))?;
        let proprio = self.input_proj_robot_state.forward(qpos)?.unsqueeze(1)?;
        Tensor::cat(&[&latent, &proprio, &image_tokens], 1)
    }

    /// The step token at diffusion steps `steps`: the time embedding as its
    /// value, and as its key with its own position added.
    fn step_time(&self, steps: &[usize]) -> Result<(Tensor, Tensor)> {
        let c = &self.config;
        let k = positions::timestep(steps, c.hidden_dim, c.timestep_embedding, self.device())?;
        let time = self.time_embed.forward(&k)?.unsqueeze(1)?;
        let time_key = time.broadcast_add(&self.denoise_step_pos_embed.unsqueeze(0)?)?;
        Ok((time, time_key))
    }

    /// The decoder's queries and their positions (`[1, L, d]`).
    fn queries(&self, noisy_actions: &Tensor, noisy_tokens: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let mut tgt = self.action_embed.forward(noisy_actions)?;
        let mut query_pos = self.query_embed.clone();
        if let Some(tokens) = noisy_tokens {
            tgt = Tensor::cat(&[&tgt, &self.token_embed.forward(tokens)?], 1)?;
            query_pos = Tensor::cat(&[&query_pos, &self.video_pos], 0)?;
        }
        Ok((tgt, query_pos.unsqueeze(0)?))
    }

    /// The heads on the decoder's output.
    fn heads(&self, decoded: &Tensor, with_tokens: bool) -> Result<Denoised> {
        let c = &self.config;
        let out = self.decoder_norm.forward(decoded)?;
        let actions = self.action_head.forward(&out.narrow(1, 0, c.chunk)?)?;
        let tokens = match with_tokens {
            true => Some(self.token_head.forward(&out.narrow(1, c.chunk, c.video_tokens())?)?),
            false => None,
        };
        Ok(Denoised { actions, tokens })
    }
}

/// The trainable network.
#[derive(Debug, Clone)]
pub struct ImaginationModel {
    pub config: PolicyConfig,
    embeddings: Embeddings,
    backbone: ResNet18,
    encoder: Vec<EncoderLayer>,
    decoder: Vec<DecoderLayer>,
}

impl ImaginationModel {
    pub fn new(config: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        let c = config;
        let (d, m) = (c.hidden_dim, vb.pp("model"));
        let t = m.pp("transformer");
        let encoder = (0..c.encoder_layers)
            .map(|i| EncoderLayer::new(d, c.heads, c.feedforward_dim, c.dropout, t.pp(format!("encoder.layers.{i}"))))
            .collect::<Result<_>>()?;
        let decoder = (0..c.decoder_layers_run())
            .map(|i| DecoderLayer::new(d, c.heads, c.feedforward_dim, c.dropout, t.pp(format!("decoder.layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            config: c.clone(),
            embeddings: Embeddings::new(c, &m)?,
            backbone: ResNet18::new(c.backbone_width, c.backbone_norm, m.pp("backbones.0.0.body"))?,
            encoder,
            decoder,
        })
    }

    pub fn device(&self) -> &Device {
        self.embeddings.device()
    }

    /// The inference model: BatchNorm folded into the backbone's
    /// convolutions, the transformer's weights packed and its positions'
    /// share of the projections precomputed, for the memory and for both
    /// query sets. For weights that no longer change. The decoder's products
    /// run in `config.precision` where this CPU computes in it
    /// ([`Precision::effective`]). The backbone and the encoder stay f32:
    /// they run once per chunk, the decoder ten times, and the encoder is
    /// where bf16 costs accuracy (on the 120×160 `sim-cube` policy, max |Δ|
    /// of the normalised actions against f32 was 1.3e-2 with the encoder's
    /// products in bf16 and 3.9e-3 with the decoder's).
    pub fn freeze(self) -> Result<FrozenModel> {
        let e = &self.embeddings;
        let (memory, query_sets) = ([e.memory_positions()?], e.query_position_sets()?);
        let precision = self.config.precision.effective();
        Ok(FrozenModel {
            backbone: self.backbone.freeze()?,
            encoder: self.encoder.into_iter().map(|l| l.freeze(&memory[0], Precision::F32)).collect::<Result<_>>()?,
            decoder: self
                .decoder
                .into_iter()
                .map(|l| l.freeze(&query_sets, &memory, precision))
                .collect::<Result<_>>()?,
            precision,
            config: self.config,
            embeddings: self.embeddings,
        })
    }

    /// `images`: `[B, cameras, 3, H, W]` in [0, 1]; `qpos`: `[B, state_dim]`
    /// already normalised. Returns the encoder output (`[B, 2 + image tokens, d]`)
    /// and its per-layer cross-attention keys and values. Dropout when `train`.
    pub fn encode(&self, images: &Tensor, qpos: &Tensor, train: bool) -> Result<EncodedObservation> {
        let e = &self.embeddings;
        let features = self.backbone.forward_t(&e.backbone_input(images)?, train)?;
        let mut src = e.memory_tokens(&features, qpos)?;
        let pos = e.memory_positions()?.unsqueeze(0)?;
        for layer in &self.encoder {
            src = layer.forward_t(&src, &pos, train)?;
        }
        let with_pos = src.broadcast_add(&pos)?;
        let cross = self.decoder.iter().map(|l| l.memory_key_values(&src, &with_pos)).collect::<Result<_>>()?;
        Ok(EncodedObservation { memory: src, cross })
    }

    /// The step token at diffusion steps `steps` (one per sample, or one for all).
    pub fn step_token(&self, steps: &[usize]) -> Result<StepToken> {
        let (time, time_key) = self.embeddings.step_time(steps)?;
        let cross = self.decoder.iter().map(|l| l.step_key_values(&time, &time_key)).collect::<Result<_>>()?;
        Ok(StepToken { cross })
    }

    /// One denoising pass at the diffusion step(s) of `step`:
    /// `noisy_actions` `[B, chunk, action_dim]`, optional `noisy_tokens`
    /// `[B, video tokens, token_dim]`, `mask` from [`super::masks::additive`].
    pub fn denoise(
        &self,
        obs: &EncodedObservation,
        step: &StepToken,
        noisy_actions: &Tensor,
        noisy_tokens: Option<&Tensor>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Denoised> {
        let (mut tgt, query_pos) = self.embeddings.queries(noisy_actions, noisy_tokens)?;
        for ((layer, memory), step) in self.decoder.iter().zip(&obs.cross).zip(&step.cross) {
            tgt = layer.forward_t(&tgt, &query_pos, memory, step, mask, train)?;
        }
        self.embeddings.heads(&tgt, noisy_tokens.is_some())
    }
}

/// The network for inference ([`ImaginationModel::freeze`]): the same
/// passes without dropout, on folded and packed weights.
#[derive(Debug, Clone)]
pub struct FrozenModel {
    pub config: PolicyConfig,
    /// What the decoder's products run in (`config.precision`, or f32 where
    /// this CPU cannot compute in it).
    pub precision: Precision,
    embeddings: Embeddings,
    backbone: FrozenResNet18,
    encoder: Vec<FrozenEncoderLayer>,
    decoder: Vec<FrozenDecoderLayer>,
}

impl FrozenModel {
    pub fn device(&self) -> &Device {
        self.embeddings.device()
    }

    /// See [`ImaginationModel::encode`].
    pub fn encode(&self, images: &Tensor, qpos: &Tensor) -> Result<EncodedObservation> {
        let e = &self.embeddings;
        let features = self.backbone.forward(&e.backbone_input(images)?)?;
        let mut src = e.memory_tokens(&features, qpos)?;
        let pos = e.memory_positions()?.unsqueeze(0)?;
        for layer in &self.encoder {
            src = layer.forward(&src, &pos)?;
        }
        let with_pos = src.broadcast_add(&pos)?;
        let cross = self.decoder.iter().map(|l| l.memory_key_values(&src, &with_pos)).collect::<Result<_>>()?;
        Ok(EncodedObservation { memory: src, cross })
    }

    /// See [`ImaginationModel::step_token`].
    pub fn step_token(&self, steps: &[usize]) -> Result<StepToken> {
        let (time, time_key) = self.embeddings.step_time(steps)?;
        let cross = self.decoder.iter().map(|l| l.step_key_values(&time, &time_key)).collect::<Result<_>>()?;
        Ok(StepToken { cross })
    }

    /// See [`ImaginationModel::denoise`]; the queries are the action queries
    /// alone or with all the video queries (the sets it was frozen for).
    pub fn denoise(
        &self,
        obs: &EncodedObservation,
        step: &StepToken,
        noisy_actions: &Tensor,
        noisy_tokens: Option<&Tensor>,
        mask: Option<&Tensor>,
    ) -> Result<Denoised> {
        let (mut tgt, query_pos) = self.embeddings.queries(noisy_actions, noisy_tokens)?;
        for ((layer, memory), step) in self.decoder.iter().zip(&obs.cross).zip(&step.cross) {
            tgt = layer.forward(&tgt, &query_pos, memory, step, mask)?;
        }
        self.embeddings.heads(&tgt, noisy_tokens.is_some())
    }
}
