//! The tokenizer's building blocks, as in Cosmos-Tokenizer's `layers3d`:
//! causal 3-D convolutions (factorised into 1×k×k space and k×1×1 time),
//! residual blocks (with the per-frame group norm of [`super::norm`]),
//! spatial and causal temporal attention, and hybrid down/up-sampling. Tensors are `[B, T, C, H, W]`;
//! names follow the public modules (`conv3d.weight`, `norm.norm.weight`…).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::kernels::{self, conv2d, softmax_last_dim, Bias};

pub use super::norm::CausalNorm;

/// `CausalConv3d`: the past is padded by repeating the first frame, so output
/// frame t sees input frames ≤ t only. Kernels are either 1×k×k or k×1×1.
#[derive(Debug, Clone)]
pub struct CausalConv3d {
    weight: Tensor,
    bias: Tensor,
    time_kernel: usize,
    space_kernel: usize,
    stride: usize,
    time_stride: usize,
    padding: usize,
}

impl CausalConv3d {
    pub fn new(
        c_in: usize,
        c_out: usize,
        (time_kernel, space_kernel): (usize, usize),
        (time_stride, stride): (usize, usize),
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let vb = vb.pp("conv3d");
        let fan_in = (c_in * time_kernel * space_kernel * space_kernel) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let init = candle_nn::Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((c_out, c_in, time_kernel, space_kernel, space_kernel), "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", init)?;
        if time_kernel > 1 && space_kernel > 1 {
            candle_core::bail!("CausalConv3d here is factorised: kernel {time_kernel}×{space_kernel}×{space_kernel}");
        }
        Ok(Self { weight, bias, time_kernel, space_kernel, stride, time_stride, padding })
    }

    pub fn device(&self) -> &candle_core::Device {
        self.weight.device()
    }

    /// 1×3×3, zero padding 1: a per-frame spatial convolution.
    pub fn spatial(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Self::new(c_in, c_out, (1, 3), (1, 1), 1, vb)
    }

    /// 3×1×1: a causal temporal convolution.
    pub fn temporal(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Self::new(c_in, c_out, (3, 1), (1, 1), 0, vb)
    }

    /// 1×1×1.
    pub fn pointwise(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Self::new(c_in, c_out, (1, 1), (1, 1), 0, vb)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, c, _, _) = x.dims5()?;
        let c_out = self.bias.dim(0)?;
        // Causal time padding: k − 1 + (1 − stride) copies of the first frame.
        let time_pad = self.time_kernel.saturating_sub(self.time_stride);
        let x = if time_pad > 0 {
            let first = x.narrow(1, 0, 1)?;
            let mut parts = vec![first; time_pad];
            parts.push(x.clone());
            Tensor::cat(&parts, 1)?
        } else {
            x.clone()
        };
        let (_, t, _, h, w) = x.dims5()?;
        if self.time_kernel > 1 {
            let k = self.time_kernel;
            let t_out = (t - k) / self.time_stride + 1;
            let mut views = Vec::with_capacity(k);
            for dt in 0..k {
                let v = x.narrow(1, dt, (t_out - 1) * self.time_stride + 1)?;
                let v = match self.time_stride {
                    1 => v,
                    s => v.pad_with_zeros(1, 0, s - 1)?.reshape((b, t_out, s, c, h, w))?.narrow(2, 0, 1)?.squeeze(2)?,
                };
                views.push(v);
            }
            // [B, T, C, k, H·W], channel-major like the kernel's [C_out, C, k].
            let stacked = Tensor::stack(&views, 3)?.reshape((b * t_out, c * k, h * w))?;
            let kernel = self.weight.reshape((c_out, c * k))?;
            let y = kernels::with_bias(&kernel, &stacked, &self.bias, Bias::PerRow, false)?;
            return y.reshape((b, t_out, c_out, h, w));
        }
        let frames = x.reshape((b * t, c, h, w))?;
        let y = if self.space_kernel == 1 && self.stride == 1 {
            let kernel = self.weight.reshape((c_out, c))?;
            let y = kernels::with_bias(&kernel, &frames.reshape((b * t, c, h * w))?, &self.bias, Bias::PerRow, false)?;
            y.reshape((b * t, c_out, h, w))?
        } else {
            conv2d(&frames, &self.weight.squeeze(2)?, Some(&self.bias), false, self.padding, self.stride)?
        };
        let (_, _, oh, ow) = y.dims4()?;
        y.reshape((b, t, c_out, oh, ow))
    }
}

/// A 1×3×3 then 3×1×1 pair (`Sequential` indices 0 and 1).
#[derive(Debug, Clone)]
pub struct FactorizedConv {
    space: CausalConv3d,
    time: CausalConv3d,
}

impl FactorizedConv {
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            space: CausalConv3d::spatial(c_in, c_out, vb.pp("0"))?,
            time: CausalConv3d::temporal(c_out, c_out, vb.pp("1"))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.time.forward(&self.space.forward(x)?)
    }
}

/// `CausalResnetBlockFactorized3d`.
#[derive(Debug, Clone)]
pub struct ResnetBlock {
    norm1: CausalNorm,
    conv1: FactorizedConv,
    norm2: CausalNorm,
    conv2: FactorizedConv,
    nin_shortcut: Option<CausalConv3d>,
}

impl ResnetBlock {
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: CausalNorm::new(c_in, vb.pp("norm1"))?,
            conv1: FactorizedConv::new(c_in, c_out, vb.pp("conv1"))?,
            norm2: CausalNorm::new(c_out, vb.pp("norm2"))?,
            conv2: FactorizedConv::new(c_out, c_out, vb.pp("conv2"))?,
            nin_shortcut: match c_in == c_out {
                true => None,
                false => Some(CausalConv3d::pointwise(c_in, c_out, vb.pp("nin_shortcut"))?),
            },
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward_silu(x)?)?;
        let h = self.conv2.forward(&self.norm2.forward_silu(&h)?)?;
        let shortcut = match &self.nin_shortcut {
            Some(conv) => conv.forward(x)?,
            None => x.clone(),
        };
        shortcut + h
    }
}

/// Single-head attention with 1×1×1 projections, over the pixels of each
/// frame (`CausalAttnBlock`) or over the frames ≤ t of each pixel
/// (`CausalTemporalAttnBlock`).
#[derive(Debug, Clone)]
pub struct AttnBlock {
    norm: CausalNorm,
    q: CausalConv3d,
    k: CausalConv3d,
    v: CausalConv3d,
    proj_out: CausalConv3d,
    temporal: bool,
}

impl AttnBlock {
    pub fn new(channels: usize, temporal: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: CausalNorm::new(channels, vb.pp("norm"))?,
            q: CausalConv3d::pointwise(channels, channels, vb.pp("q"))?,
            k: CausalConv3d::pointwise(channels, channels, vb.pp("k"))?,
            v: CausalConv3d::pointwise(channels, channels, vb.pp("v"))?,
            proj_out: CausalConv3d::pointwise(channels, channels, vb.pp("proj_out"))?,
            temporal,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let n = self.norm.forward(x)?;
        let (q, k, v) = (self.q.forward(&n)?, self.k.forward(&n)?, self.v.forward(&n)?);
        let scale = (c as f64).powf(-0.5);
        let out = if self.temporal {
            // [B, T, C, H, W] → [B·H·W, T, C]
            let seq = |x: &Tensor| x.permute((0, 3, 4, 1, 2))?.reshape((b * h * w, t, c));
            let (q, k, v) = (seq(&q)?, seq(&k)?, seq(&v)?);
            let scores = (kernels::matmul(&q, &k.t()?)? * scale)?;
            let future: Vec<f32> =
                (0..t).flat_map(|i| (0..t).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
            let mask = Tensor::from_vec(future, (1, t, t), x.device())?;
            let weights = softmax_last_dim(&scores.broadcast_add(&mask)?)?;
            kernels::matmul(&weights, &v)?.reshape((b, h, w, t, c))?.permute((0, 3, 4, 1, 2))?
        } else {
            // [B·T, H·W, C] queries against [B·T, C, H·W] keys.
            let q = q.reshape((b * t, c, h * w))?.transpose(1, 2)?;
            let k = k.reshape((b * t, c, h * w))?;
            let v = v.reshape((b * t, c, h * w))?;
            let weights = softmax_last_dim(&(kernels::matmul(&q, &k)? * scale)?)?;
            kernels::matmul(&v, &weights.transpose(1, 2)?)?.reshape((b, t, c, h, w))?
        };
        x + self.proj_out.forward(&out.contiguous()?)?
    }
}

/// `Sequential(CausalAttnBlock, CausalTemporalAttnBlock)`.
#[derive(Debug, Clone)]
pub struct SpaceTimeAttention {
    space: AttnBlock,
    time: AttnBlock,
}

impl SpaceTimeAttention {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            space: AttnBlock::new(channels, false, vb.pp("0"))?,
            time: AttnBlock::new(channels, true, vb.pp("1"))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.time.forward(&self.space.forward(x)?)
    }
}

/// The mean of every 2×2 block of pixels.
fn avg_pool_space(x: &Tensor) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    x.reshape(vec![b, t, c, h / 2, 2, w / 2, 2])?.mean(6)?.mean(4)
}

/// Repeats every row and column twice (nearest-neighbour 2×).
fn upsample_space(x: &Tensor) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    x.reshape(vec![b, t, c, h, 1, w, 1])?.broadcast_as(vec![b, t, c, h, 2, w, 2])?.reshape((b, t, c, 2 * h, 2 * w))
}

fn repeat_first_frame(x: &Tensor) -> Result<Tensor> {
    Tensor::cat(&[x.narrow(1, 0, 1)?, x.clone()], 1)
}

/// `CausalHybridDownsample3d`: a strided convolution plus average pooling,
/// in space (1×3×3 / 2) and in time (3×1×1 / 2), then a 1×1×1 convolution.
#[derive(Debug, Clone)]
pub struct HybridDownsample {
    conv1: CausalConv3d,
    conv2: CausalConv3d,
    conv3: CausalConv3d,
    space: bool,
    time: bool,
}

impl HybridDownsample {
    pub fn new(channels: usize, space: bool, time: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: CausalConv3d::new(channels, channels, (1, 3), (1, 2), 0, vb.pp("conv1"))?,
            conv2: CausalConv3d::new(channels, channels, (3, 1), (2, 1), 0, vb.pp("conv2"))?,
            conv3: CausalConv3d::pointwise(channels, channels, vb.pp("conv3"))?,
            space,
            time,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !self.space && !self.time {
            return Ok(x.clone());
        }
        let mut x = x.clone();
        if self.space {
            let padded = x.pad_with_zeros(3, 0, 1)?.pad_with_zeros(4, 0, 1)?;
            let (h, w) = (x.dim(3)?, x.dim(4)?);
            let pooled = avg_pool_space(&padded.narrow(3, 0, h)?.narrow(4, 0, w)?)?;
            x = (self.conv1.forward(&padded)? + pooled)?;
        }
        if self.time {
            let padded = repeat_first_frame(&x)?;
            let t = padded.dim(1)?;
            let (b, _, c, h, w) = padded.dims5()?;
            let pooled = padded.narrow(1, 0, t / 2 * 2)?.reshape((b, t / 2, 2, c * h, w))?.mean(2)?.reshape((
                b,
                t / 2,
                c,
                h,
                w,
            ))?;
            x = (self.conv2.forward(&padded)? + pooled)?;
        }
        self.conv3.forward(&x)
    }
}

/// `CausalHybridUpsample3d`: repeat frames (the first once) and pixels,
/// each followed by a residual convolution, then a 1×1×1 convolution.
#[derive(Debug, Clone)]
pub struct HybridUpsample {
    conv1: CausalConv3d,
    conv2: CausalConv3d,
    conv3: CausalConv3d,
    space: bool,
    time: bool,
}

impl HybridUpsample {
    pub fn new(channels: usize, space: bool, time: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: CausalConv3d::temporal(channels, channels, vb.pp("conv1"))?,
            conv2: CausalConv3d::spatial(channels, channels, vb.pp("conv2"))?,
            conv3: CausalConv3d::pointwise(channels, channels, vb.pp("conv3"))?,
            space,
            time,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !self.space && !self.time {
            return Ok(x.clone());
        }
        let mut x = x.clone();
        if self.time {
            // Every frame twice but the first once (a single frame stays one).
            let (b, t, c, h, w) = x.dims5()?;
            if t > 1 {
                let doubled = x.unsqueeze(2)?.broadcast_as((b, t, 2, c, h, w))?.reshape((b, 2 * t, c, h, w))?;
                x = doubled.narrow(1, 1, 2 * t - 1)?;
            }
            x = (self.conv1.forward(&x)? + &x)?;
        }
        if self.space {
            let up = upsample_space(&x)?;
            x = (self.conv2.forward(&up)? + up)?;
        }
        self.conv3.forward(&x)
    }
}
