//! The policy's configuration, as data: what a checkpoint's `config.json`
//! holds and what `--preset` picks. Presets follow the paper's appendix.

use serde::{Deserialize, Serialize};

pub use crate::kernels::Precision;
use crate::weights::FieldError;

/// Self-attention mask of the joint action + video decoder (POLICY.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttentionMask {
    /// Every query sees every query.
    Full,
    /// Actions see actions, video sees video.
    Decoupled,
    /// Actions see actions; video sees all video and the "prior" actions.
    Unidirectional,
    /// Actions see actions; video of latent frame t sees video ≤ t and the actions up to t.
    Causal,
}

/// How the backbone normalises its convolutions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackboneNorm {
    /// The paper's: BatchNorm whose statistics and affine are constants, for
    /// pretrained weights. From scratch it is the identity, and the
    /// un-normalised ResNet's features grow block by block.
    #[default]
    FrozenBatchNorm,
    /// GroupNorm, trainable affine, one group per 16 channels (Diffusion
    /// Policy's change to ResNet-18 for training from scratch).
    GroupNorm,
}

/// How the diffusion step is turned into a sinusoid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimestepEmbedding {
    /// Frequencies `exp(−ln(10⁴)·j/half)`.
    Standard,
    /// The public implementation's divisor `half − 1` (imported checkpoints).
    Official,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub preset: String,
    /// Cameras the backbone sees, concatenated along width, in this order.
    pub cameras: Vec<String>,
    /// The camera whose future the video tokens describe.
    pub video_camera: String,
    pub image_height: usize,
    pub image_width: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Actions per chunk (the number of action queries).
    pub chunk: usize,
    /// ResNet-18 base width (64 in the paper; smaller for `tiny`).
    pub backbone_width: usize,
    #[serde(default)]
    pub backbone_norm: BackboneNorm,
    pub hidden_dim: usize,
    pub heads: usize,
    pub feedforward_dim: usize,
    pub dropout: f64,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    /// Which decoder layer's (normalised) output the heads read. `None`: the
    /// last. The public implementation reads layer 0; then only it is computed.
    pub decoder_output_layer: Option<usize>,
    pub timestep_embedding: TimestepEmbedding,
    pub attention: AttentionMask,
    pub video: VideoTokens,
    pub diffusion: Diffusion,
    pub train: Training,
    /// Inference: the number format of the decoder's products (`f32`, or
    /// `bf16` on CPUs with AVX512-BF16). Absent: f32.
    #[serde(default, skip_serializing_if = "is_f32")]
    pub precision: Precision,
}

fn is_f32(p: &Precision) -> bool {
    *p == Precision::F32
}

/// Future video tokens (from the tokenizer issue): frames `t+stride … t+predict_frames`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoTokens {
    pub predict_frames: usize,
    pub frame_stride: usize,
    /// Tokenizer compression: frames per latent frame, pixels per latent pixel.
    pub temporal_compression: usize,
    pub spatial_compression: usize,
    pub latent_channels: usize,
    /// Patch side over the latent grid.
    pub patch: usize,
    /// (height, width) of the frames the video tokens are made from, when
    /// smaller than the observation: the policy can see a small object at a
    /// resolution its tokenizer would take four times as long to learn.
    /// Absent: the observation's size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_size: Option<(usize, usize)>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Diffusion {
    pub train_steps: usize,
    pub inference_steps: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Training {
    pub lr: f64,
    pub lr_backbone: f64,
    pub weight_decay: f64,
    pub batch_size: usize,
    pub warmup_steps: usize,
    pub steps: usize,
    /// Weight w of the video-token MSE (0: the "without video prediction" ablation).
    pub token_loss_weight: f64,
    /// RandomShift padding (rows, columns) in pixels; 0 disables it.
    pub shift_pad: (usize, usize),
    pub checkpoint_every: usize,
    /// Probability that a training sample's joint state is replaced by the
    /// dataset's mean state (0 in the paper). Scripted demonstrations start
    /// from one pose and the arm's own position soon tells where it is
    /// going, so a policy can fit them while ignoring the image; without
    /// the state it must find the object in the image.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub state_dropout: f64,
}

fn is_zero(p: &f64) -> bool {
    *p == 0.0
}

impl PolicyConfig {
    pub const PRESETS: [&'static str; 4] = ["aloha", "robotwin", "real", "tiny"];

    pub fn preset(name: &str) -> Option<PolicyConfig> {
        let aloha = PolicyConfig {
            preset: "aloha".into(),
            cameras: vec!["top".into()],
            video_camera: "top".into(),
            image_height: 480,
            image_width: 640,
            state_dim: 14,
            action_dim: 14,
            chunk: 100,
            backbone_width: 64,
            backbone_norm: BackboneNorm::FrozenBatchNorm,
            hidden_dim: 512,
            heads: 8,
            feedforward_dim: 3200,
            dropout: 0.1,
            encoder_layers: 4,
            decoder_layers: 7,
            decoder_output_layer: None,
            timestep_embedding: TimestepEmbedding::Standard,
            attention: AttentionMask::Unidirectional,
            video: VideoTokens {
                predict_frames: 40,
                frame_stride: 5,
                temporal_compression: 4,
                spatial_compression: 8,
                latent_channels: 6,
                patch: 5,
                frame_size: None,
            },
            diffusion: Diffusion { train_steps: 100, inference_steps: 10 },
            train: Training {
                lr: 5e-5,
                lr_backbone: 1e-5,
                weight_decay: 1e-4,
                batch_size: 32,
                warmup_steps: 500,
                steps: 100_000,
                token_loss_weight: 0.2,
                shift_pad: (15, 20),
                checkpoint_every: 5_000,
                state_dropout: 0.0,
            },
            precision: Precision::F32,
        };
        Some(match name {
            "aloha" => aloha,
            "robotwin" => {
                let mut c = aloha;
                c.preset = "robotwin".into();
                c.chunk = 20;
                c.video.predict_frames = 20;
                c.image_height = 240;
                c.image_width = 320;
                c.train.lr = 1e-4;
                c.train.batch_size = 256;
                c.train.shift_pad = (8, 10);
                c
            }
            "real" => {
                let mut c = aloha;
                c.preset = "real".into();
                c.chunk = 40;
                c
            }
            "tiny" => {
                let mut c = aloha;
                c.preset = "tiny".into();
                c.image_height = 80;
                c.image_width = 120;
                c.chunk = 20;
                c.backbone_width = 8;
                c.hidden_dim = 32;
                c.heads = 2;
                c.feedforward_dim = 64;
                c.dropout = 0.0;
                c.encoder_layers = 1;
                c.decoder_layers = 2;
                c.video.predict_frames = 20;
                c.train = Training {
                    lr: 1e-3,
                    lr_backbone: 1e-3,
                    weight_decay: 1e-4,
                    batch_size: 8,
                    warmup_steps: 10,
                    steps: 300,
                    token_loss_weight: 0.2,
                    shift_pad: (2, 3),
                    checkpoint_every: 100,
                    state_dropout: 0.0,
                };
                c
            }
            _ => return None,
        })
    }

    /// Channels out of the backbone's layer4.
    pub fn backbone_channels(&self) -> usize {
        self.backbone_width * 8
    }

    /// Backbone feature map (rows, columns) for one camera (stride 32).
    pub fn feature_size(&self) -> (usize, usize) {
        (self.image_height.div_ceil(32), self.image_width.div_ceil(32))
    }

    /// Image tokens: the feature maps of all cameras side by side.
    pub fn image_tokens(&self) -> usize {
        let (h, w) = self.feature_size();
        h * w * self.cameras.len()
    }

    /// Encoder input: latent token, proprio token, image tokens.
    pub fn memory_tokens(&self) -> usize {
        2 + self.image_tokens()
    }

    /// Predicted latent frames (the current frame's latent is not predicted).
    pub fn latent_frames(&self) -> usize {
        self.video.predict_frames / (self.video.frame_stride * self.video.temporal_compression)
    }

    /// (height, width) of the video tokens' frames: the imagined frames'
    /// size, and the size the tokenizer encodes the real future at.
    pub fn video_size(&self) -> (usize, usize) {
        self.video.frame_size.unwrap_or((self.image_height, self.image_width))
    }

    /// Patch grid (rows, columns) of one latent frame.
    pub fn patch_grid(&self) -> (usize, usize) {
        let s = self.video.spatial_compression * self.video.patch;
        let (h, w) = self.video_size();
        (h / s, w / s)
    }

    pub fn tokens_per_latent_frame(&self) -> usize {
        let (h, w) = self.patch_grid();
        h * w
    }

    pub fn video_tokens(&self) -> usize {
        self.latent_frames() * self.tokens_per_latent_frame()
    }

    /// Values per video token: channels × patch × patch.
    pub fn token_dim(&self) -> usize {
        self.video.latent_channels * self.video.patch * self.video.patch
    }

    /// The decoder layers that must run to produce the output that is read.
    pub fn decoder_layers_run(&self) -> usize {
        match self.decoder_output_layer {
            Some(l) => l + 1,
            None => self.decoder_layers,
        }
    }

    /// A description of the first inconsistency, naming the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        let err = |field: &str, why: String| Err(FieldError::new(field, why));
        if self.cameras.is_empty() {
            return err("cameras", "at least one camera is needed".into());
        }
        if !self.cameras.contains(&self.video_camera) {
            return err("video_camera", format!("`{}` is not one of `cameras`", self.video_camera));
        }
        if self.hidden_dim == 0 || !self.hidden_dim.is_multiple_of(self.heads.max(1)) || self.heads == 0 {
            return err("hidden_dim", format!("{} must be a multiple of heads ({})", self.hidden_dim, self.heads));
        }
        if !self.hidden_dim.is_multiple_of(4) {
            return err("hidden_dim", "must be a multiple of 4 (sine positions)".into());
        }
        for (name, v) in [
            ("chunk", self.chunk),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("backbone_width", self.backbone_width),
            ("encoder_layers", self.encoder_layers),
            ("decoder_layers", self.decoder_layers),
            ("image_height", self.image_height),
            ("image_width", self.image_width),
        ] {
            if v == 0 {
                return err(name, "must be positive".into());
            }
        }
        if self.chunk > foresight_runtime::msg::MAX_HORIZON {
            return err(
                "chunk",
                format!("{} exceeds the bus's ActionChunk ({})", self.chunk, foresight_runtime::msg::MAX_HORIZON),
            );
        }
        if self.action_dim > foresight_runtime::msg::MAX_ACTION_DIM {
            return err(
                "action_dim",
                format!("{} exceeds {}", self.action_dim, foresight_runtime::msg::MAX_ACTION_DIM),
            );
        }
        if !(0.0..=1.0).contains(&self.train.state_dropout) {
            return err("train.state_dropout", format!("{} is not a probability (0 to 1)", self.train.state_dropout));
        }
        if let Some(l) = self.decoder_output_layer {
            if l >= self.decoder_layers {
                return err("decoder_output_layer", format!("{l} but there are {} layers", self.decoder_layers));
            }
        }
        let v = &self.video;
        let per_latent = v.frame_stride * v.temporal_compression;
        if per_latent == 0 || !v.predict_frames.is_multiple_of(per_latent) || v.predict_frames == 0 {
            return err(
                "video.predict_frames",
                format!(
                    "{} must be a positive multiple of frame_stride × temporal_compression ({per_latent})",
                    v.predict_frames
                ),
            );
        }
        let s = v.spatial_compression * v.patch;
        let (vh, vw) = self.video_size();
        let field = if v.frame_size.is_some() { "video.frame_size" } else { "image_height" };
        if s == 0 || !vh.is_multiple_of(s) || !vw.is_multiple_of(s) {
            return err(field, format!("{vh}×{vw} must be multiples of spatial_compression × patch ({s})"));
        }
        if vh > self.image_height || vw > self.image_width {
            return err(
                field,
                format!("{vh}×{vw} is larger than the observation ({}×{})", self.image_height, self.image_width),
            );
        }
        if self.diffusion.inference_steps == 0
            || !self.diffusion.train_steps.is_multiple_of(self.diffusion.inference_steps)
        {
            return err(
                "diffusion.inference_steps",
                format!("{} must divide train_steps ({})", self.diffusion.inference_steps, self.diffusion.train_steps),
            );
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return err("dropout", format!("{} is not in [0, 1)", self.dropout));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_match_the_paper() {
        for name in PolicyConfig::PRESETS {
            let c = PolicyConfig::preset(name).unwrap();
            c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let a = PolicyConfig::preset("aloha").unwrap();
        assert_eq!(a.feature_size(), (15, 20));
        assert_eq!(a.memory_tokens(), 302);
        assert_eq!(a.latent_frames(), 2);
        assert_eq!(a.tokens_per_latent_frame(), 192);
        assert_eq!(a.video_tokens(), 384);
        assert_eq!(a.token_dim(), 150);
        let r = PolicyConfig::preset("robotwin").unwrap();
        assert_eq!((r.chunk, r.latent_frames(), r.tokens_per_latent_frame()), (20, 1, 48));
        assert!(PolicyConfig::preset("nope").is_none());
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = PolicyConfig::preset("tiny").unwrap();
        c.decoder_output_layer = Some(5);
        assert_eq!(c.validate().unwrap_err().field, "decoder_output_layer");
        let mut c = PolicyConfig::preset("tiny").unwrap();
        c.image_width = 100;
        assert_eq!(c.validate().unwrap_err().field, "image_height");
        let mut c = PolicyConfig::preset("tiny").unwrap();
        c.video.frame_size = Some((40, 61));
        assert_eq!(c.validate().unwrap_err().field, "video.frame_size");
        let mut c = PolicyConfig::preset("tiny").unwrap();
        c.train.state_dropout = 1.5;
        assert_eq!(c.validate().unwrap_err().field, "train.state_dropout");
    }

    #[test]
    fn video_tokens_can_come_from_smaller_frames() {
        let mut c = PolicyConfig::preset("tiny").unwrap();
        let tokens = c.video_tokens();
        c.image_height *= 2;
        c.image_width *= 2;
        c.video.frame_size = Some((80, 120));
        c.validate().unwrap();
        assert_eq!((c.video_size(), c.video_tokens()), ((80, 120), tokens));
        assert_eq!(c.feature_size(), (5, 8));
    }

    #[test]
    fn state_dropout_is_optional_and_left_out_when_off() {
        let c = PolicyConfig::preset("tiny").unwrap();
        let json = serde_json::to_string(&c).unwrap();
        assert!(!json.contains("state_dropout"), "{json}");
        let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
        v["train"]["state_dropout"] = 0.3.into();
        let back: PolicyConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back.train.state_dropout, 0.3);
    }
}
