//! The network: an ACT/DETR-style observation encoder and a joint denoising
//! decoder over action queries and video-token queries. Weight names follow
//! the public implementation's state dict (`model.…`).

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::backbone::ResNet18;
use super::config::PolicyConfig;
use super::nn::{linear, LayerNorm, Linear, Mlp, Pointwise};
use super::positions;
use super::transformer::{DecoderLayer, EncoderLayer, KeyValues};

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

#[derive(Debug, Clone)]
pub struct ImaginationModel {
    pub config: PolicyConfig,
    backbone: ResNet18,
    input_proj: Pointwise,
    input_proj_robot_state: Linear,
    latent_token: Tensor,
    additional_pos_embed: Tensor,
    denoise_step_pos_embed: Tensor,
    query_embed: Tensor,
    encoder: Vec<EncoderLayer>,
    decoder: Vec<DecoderLayer>,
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

impl ImaginationModel {
    pub fn new(config: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        let c = config;
        let d = c.hidden_dim;
        let device = vb.device().clone();
        let m = vb.pp("model");
        let t = m.pp("transformer");
        let embedding = |n: usize, name: &str| {
            m.get_with_hints((n, d), &format!("{name}.weight"), Init::Randn { mean: 0.0, stdev: 1.0 })
        };
        let input_proj = Pointwise::new(c.backbone_channels(), d, m.pp("input_proj"))?;
        let latent_out_proj = linear(LATENT_DIM, d, m.pp("latent_out_proj"))?;
        let latent_token = latent_out_proj.bias().clone();
        let encoder = (0..c.encoder_layers)
            .map(|i| EncoderLayer::new(d, c.heads, c.feedforward_dim, c.dropout, t.pp(format!("encoder.layers.{i}"))))
            .collect::<Result<_>>()?;
        let decoder = (0..c.decoder_layers_run())
            .map(|i| DecoderLayer::new(d, c.heads, c.feedforward_dim, c.dropout, t.pp(format!("decoder.layers.{i}"))))
            .collect::<Result<_>>()?;
        let (fh, fw) = c.feature_size();
        let one_camera = positions::sine_2d(fh, fw, d, &device)?.reshape((fh, fw, d))?;
        let image_pos = Tensor::cat(&vec![&one_camera; c.cameras.len()], 1)?.reshape(((), d))?;
        let (gh, gw) = c.patch_grid();
        let video_pos = positions::video_tokens(c.latent_frames(), gh, gw, d, &device)?;
        Ok(Self {
            config: c.clone(),
            backbone: ResNet18::new(c.backbone_width, m.pp("backbones.0.0.body"))?,
            input_proj,
            input_proj_robot_state: linear(c.state_dim, d, m.pp("input_proj_robot_state"))?,
            latent_token,
            additional_pos_embed: embedding(2, "additional_pos_embed")?,
            denoise_step_pos_embed: embedding(1, "denoise_step_pos_embed")?,
            query_embed: embedding(c.chunk, "query_embed")?,
            encoder,
            decoder,
            decoder_norm: LayerNorm::new(d, t.pp("decoder.norm"))?,
            time_embed: Mlp::new(d, d, d, t.pp("time_embed"))?,
            action_embed: Mlp::new(c.action_dim, d, d, t.pp("action_embed"))?,
            token_embed: Mlp::new(c.token_dim(), d, d, t.pp("token_embed"))?,
            action_head: linear(d, c.action_dim, m.pp("action_head"))?,
            token_head: Mlp::new(d, d, c.token_dim(), m.pp("token_head"))?,
            image_pos,
            video_pos,
            mean: Tensor::new(&IMAGENET_MEAN, &device)?.reshape((1, 3, 1, 1))?,
            std: Tensor::new(&IMAGENET_STD, &device)?.reshape((1, 3, 1, 1))?,
        })
    }

    pub fn device(&self) -> &Device {
        self.mean.device()
    }

    /// Prepares the inference path: BatchNorm folded into the backbone's
    /// convolutions, the transformer's weights packed and its positions'
    /// share of the projections precomputed, for the memory and for the
    /// action queries alone (`predict`) and with the video queries
    /// (`imagine`). For a model whose weights no longer change:
    /// [`super::Policy`] freezes its own copy.
    pub fn freeze(&mut self) -> Result<()> {
        let with_video = Tensor::cat(&[&self.query_embed, &self.video_pos], 0)?;
        let query_sets = [self.query_embed.clone(), with_video];
        self.backbone.freeze()?;
        let memory = [self.memory_positions()?];
        self.encoder.iter_mut().try_for_each(|layer| layer.freeze(&memory[0]))?;
        self.decoder.iter_mut().try_for_each(|layer| layer.freeze(&query_sets, &memory))
    }

    /// The positions of the encoder's tokens (latent, proprioception, image), `[L, d]`.
    fn memory_positions(&self) -> Result<Tensor> {
        Tensor::cat(&[&self.additional_pos_embed, &self.image_pos], 0)
    }

    /// `images`: `[B, cameras, 3, H, W]` in [0, 1]; `qpos`: `[B, state_dim]`
    /// already normalised. Returns the encoder output (`[B, 2 + image tokens, d]`)
    /// and its per-layer cross-attention keys and values.
    pub fn encode(&self, images: &Tensor, qpos: &Tensor, train: bool) -> Result<EncodedObservation> {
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
        let x = images.reshape((b * cams, 3, h, w))?.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        let features = self.input_proj.forward(&self.backbone.forward(&x, train)?)?;
        let (_, d, fh, fw) = features.dims4()?;
        // [B·cams, d, fh, fw] → [B, fh, cams·fw, d]: cameras side by side.
        let image_tokens =
            features.reshape((b, cams, d, fh, fw))?.permute((0, 3, 1, 4, 2))?.reshape((b, fh * cams * fw, d))?;
        let latent = self.latent_token.reshape((1, 1, d))?.broadcast_as((b, 1, d))?;
        let proprio = self.input_proj_robot_state.forward(qpos)?.unsqueeze(1)?;
        let mut src = Tensor::cat(&[&latent, &proprio, &image_tokens], 1)?;
        let pos = self.memory_positions()?.unsqueeze(0)?;
        for layer in &self.encoder {
            src = layer.forward(&src, &pos, train)?;
        }
        let with_pos = src.broadcast_add(&pos)?;
        let cross = self.decoder.iter().map(|l| l.memory_key_values(&src, &with_pos)).collect::<Result<_>>()?;
        Ok(EncodedObservation { memory: src, cross })
    }

    /// The step token at diffusion steps `steps` (one per sample, or one
    /// for all): the time embedding as its value, plus its own position as
    /// its key.
    pub fn step_token(&self, steps: &[usize]) -> Result<StepToken> {
        let c = &self.config;
        let k = positions::timestep(steps, c.hidden_dim, c.timestep_embedding, self.device())?;
        let time = self.time_embed.forward(&k)?.unsqueeze(1)?;
        let time_key = time.broadcast_add(&self.denoise_step_pos_embed.unsqueeze(0)?)?;
        let cross = self.decoder.iter().map(|l| l.cross_attn.key_values(&time_key, &time)).collect::<Result<_>>()?;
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
        let c = &self.config;
        let b = noisy_actions.dim(0)?;
        let mut tgt = self.action_embed.forward(noisy_actions)?;
        let mut query_pos = self.query_embed.clone();
        if let Some(tokens) = noisy_tokens {
            tgt = Tensor::cat(&[&tgt, &self.token_embed.forward(tokens)?], 1)?;
            query_pos = Tensor::cat(&[&query_pos, &self.video_pos], 0)?;
        }
        let query_pos = query_pos.unsqueeze(0)?;
        for ((layer, memory), step) in self.decoder.iter().zip(&obs.cross).zip(&step.cross) {
            tgt = layer.forward(&tgt, &query_pos, memory, step, mask, train)?;
        }
        let out = self.decoder_norm.forward(&tgt)?;
        let actions = self.action_head.forward(&out.narrow(1, 0, c.chunk)?)?;
        let tokens = match noisy_tokens {
            Some(_) => Some(self.token_head.forward(&out.narrow(1, c.chunk, c.video_tokens())?)?),
            None => None,
        };
        debug_assert_eq!(actions.dims3()?, (b, c.chunk, c.action_dim));
        Ok(Denoised { actions, tokens })
    }
}
