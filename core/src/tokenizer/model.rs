//! Encoder, decoder and the whole tokenizer, with Cosmos's module names
//! (`encoder.down.0.block.1.conv2.0.conv3d.weight`, `quant_conv`, …).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::config::TokenizerConfig;
use super::fsq::Fsq;
use super::layers::{
    CausalConv3d, CausalNorm, FactorizedConv, HybridDownsample, HybridUpsample, ResnetBlock, SpaceTimeAttention,
};
use super::patching::{haar_patch, haar_unpatch};

/// One resolution level: residual blocks, optional attention after each,
/// optional resampling after all of them.
#[derive(Debug, Clone)]
struct Level<R> {
    blocks: Vec<ResnetBlock>,
    attn: Vec<SpaceTimeAttention>,
    resample: Option<R>,
}

/// `block_1`, `attn_1`, `block_2` at the lowest resolution.
#[derive(Debug, Clone)]
struct Middle {
    block_1: ResnetBlock,
    attn_1: SpaceTimeAttention,
    block_2: ResnetBlock,
}

impl Middle {
    fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            block_1: ResnetBlock::new(channels, channels, vb.pp("block_1"))?,
            attn_1: SpaceTimeAttention::new(channels, vb.pp("attn_1"))?,
            block_2: ResnetBlock::new(channels, channels, vb.pp("block_2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.block_1.forward(x)?;
        let h = self.attn_1.forward(&h)?;
        self.block_2.forward(&h)
    }
}

/// `EncoderFactorized`: Haar patching, then convolutions down to `z_channels`.
#[derive(Debug, Clone)]
pub struct Encoder {
    patch: usize,
    conv_in: FactorizedConv,
    down: Vec<Level<HybridDownsample>>,
    mid: Middle,
    norm_out: CausalNorm,
    conv_out: FactorizedConv,
}

impl Encoder {
    pub fn new(c: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let p = c.patch_size;
        let conv_in = FactorizedConv::new(c.in_channels * p * p * p, c.channels, vb.pp("conv_in"))?;
        let mut down = Vec::new();
        let mut block_in = c.channels;
        for (i, mult) in c.channels_mult.iter().enumerate() {
            let vb = vb.pp("down").pp(i);
            let block_out = c.channels * mult;
            let (mut blocks, mut attn) = (Vec::new(), Vec::new());
            for j in 0..c.num_res_blocks {
                blocks.push(ResnetBlock::new(block_in, block_out, vb.pp("block").pp(j))?);
                block_in = block_out;
                if c.level_has_attention(i) {
                    attn.push(SpaceTimeAttention::new(block_in, vb.pp("attn").pp(j))?);
                }
            }
            let resample = match c.encoder_down(i) {
                Some((space, time)) => Some(HybridDownsample::new(block_in, space, time, vb.pp("downsample"))?),
                None => None,
            };
            down.push(Level { blocks, attn, resample });
        }
        Ok(Self {
            patch: p,
            conv_in,
            down,
            mid: Middle::new(block_in, vb.pp("mid"))?,
            norm_out: CausalNorm::new(block_in, vb.pp("norm_out"))?,
            conv_out: FactorizedConv::new(block_in, c.z_channels, vb.pp("conv_out"))?,
        })
    }

    pub fn forward(&self, frames: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(&haar_patch(frames, self.patch)?)?;
        for level in &self.down {
            for (j, block) in level.blocks.iter().enumerate() {
                h = block.forward(&h)?;
                if let Some(attn) = level.attn.get(j) {
                    h = attn.forward(&h)?;
                }
            }
            if let Some(down) = &level.resample {
                h = down.forward(&h)?;
            }
        }
        let h = self.mid.forward(&h)?;
        self.conv_out.forward(&self.norm_out.forward_silu(&h)?)
    }
}

/// `DecoderFactorized`: the mirror image, ending in the inverse Haar transform.
#[derive(Debug, Clone)]
pub struct Decoder {
    patch: usize,
    conv_in: FactorizedConv,
    mid: Middle,
    /// Indexed like the checkpoint (`up.0` is the highest resolution); run last to first.
    up: Vec<Level<HybridUpsample>>,
    norm_out: CausalNorm,
    conv_out: FactorizedConv,
}

impl Decoder {
    pub fn new(c: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let p = c.patch_size;
        let levels = c.num_resolutions();
        let mut block_in = c.channels * c.channels_mult[levels - 1];
        let conv_in = FactorizedConv::new(c.z_channels, block_in, vb.pp("conv_in"))?;
        let mid = Middle::new(block_in, vb.pp("mid"))?;
        let mut up = Vec::new();
        for i in (0..levels).rev() {
            let vb = vb.pp("up").pp(i);
            let block_out = c.channels * c.channels_mult[i];
            let (mut blocks, mut attn) = (Vec::new(), Vec::new());
            for j in 0..=c.num_res_blocks {
                blocks.push(ResnetBlock::new(block_in, block_out, vb.pp("block").pp(j))?);
                block_in = block_out;
                if c.level_has_attention(i) {
                    attn.push(SpaceTimeAttention::new(block_in, vb.pp("attn").pp(j))?);
                }
            }
            let resample = match c.decoder_up(i) {
                Some((space, time)) => Some(HybridUpsample::new(block_in, space, time, vb.pp("upsample"))?),
                None => None,
            };
            up.insert(0, Level { blocks, attn, resample });
        }
        let out_ch = c.in_channels * p * p * p;
        Ok(Self {
            patch: p,
            conv_in,
            mid,
            up,
            norm_out: CausalNorm::new(block_in, vb.pp("norm_out"))?,
            conv_out: FactorizedConv::new(block_in, out_ch, vb.pp("conv_out"))?,
        })
    }

    pub fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = self.mid.forward(&self.conv_in.forward(z)?)?;
        for level in self.up.iter().rev() {
            for (j, block) in level.blocks.iter().enumerate() {
                h = block.forward(&h)?;
                if let Some(attn) = level.attn.get(j) {
                    h = attn.forward(&h)?;
                }
            }
            if let Some(up) = &level.resample {
                h = up.forward(&h)?;
            }
        }
        let h = self.conv_out.forward(&self.norm_out.forward_silu(&h)?)?;
        haar_unpatch(&h, self.patch)
    }
}

/// `CausalDiscreteVideoTokenizer` with FSQ: frames `[B, 1 + 4k, 3, H, W]` in
/// [-1, 1] ↔ codes `[B, 1 + k, 6, H/8, W/8]` in [-1, 1].
#[derive(Debug, Clone)]
pub struct VideoTokenizer {
    pub config: TokenizerConfig,
    encoder: Encoder,
    quant_conv: CausalConv3d,
    post_quant_conv: CausalConv3d,
    decoder: Decoder,
    pub fsq: Fsq,
}

impl VideoTokenizer {
    pub fn new(config: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let e = config.embedding_dim();
        Ok(Self {
            config: config.clone(),
            encoder: Encoder::new(config, vb.pp("encoder"))?,
            quant_conv: CausalConv3d::pointwise(config.z_channels, e, vb.pp("quant_conv"))?,
            post_quant_conv: CausalConv3d::pointwise(e, config.z_channels, vb.pp("post_quant_conv"))?,
            decoder: Decoder::new(config, vb.pp("decoder"))?,
            fsq: Fsq::new(&config.levels),
        })
    }

    pub fn device(&self) -> &candle_core::Device {
        self.quant_conv.device()
    }

    /// Checks that `frames` is `[B, 1 + T·k, C, H, W]` with H and W multiples
    /// of the spatial compression.
    pub fn check_frames(&self, frames: &Tensor) -> Result<()> {
        let c = &self.config;
        let (_, t, ch, h, w) = frames.dims5()?;
        if c.latent_frames(t).is_none() {
            candle_core::bail!("{t} frames: the tokenizer takes 1 + {}·k frames", c.temporal_compression);
        }
        let s = c.spatial_compression;
        if h % s != 0 || w % s != 0 || ch != c.in_channels {
            candle_core::bail!(
                "frames of {ch}×{h}×{w}: the tokenizer takes {}×H×W with H and W multiples of {s}",
                c.in_channels
            );
        }
        Ok(())
    }

    /// The encoder's continuous latents before quantisation.
    pub fn encode_latents(&self, frames: &Tensor) -> Result<Tensor> {
        self.check_frames(frames)?;
        self.quant_conv.forward(&self.encoder.forward(frames)?)
    }

    /// Frames → FSQ codes.
    pub fn encode(&self, frames: &Tensor) -> Result<Tensor> {
        self.fsq.quantize(&self.encode_latents(frames)?, 2, false)
    }

    /// FSQ codes → frames (values are not clamped).
    pub fn decode(&self, codes: &Tensor) -> Result<Tensor> {
        self.decoder.forward(&self.post_quant_conv.forward(codes)?)
    }

    /// Encode, quantise (straight-through when training) and decode.
    pub fn reconstruct(&self, frames: &Tensor, train: bool) -> Result<Tensor> {
        let codes = self.fsq.quantize(&self.encode_latents(frames)?, 2, train)?;
        self.decode(&codes)
    }
}
