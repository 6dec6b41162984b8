//! Small layers shared by the backbone and the transformer. Each has a
//! `train` flag where the fused inference kernels (candle's layer-norm and
//! last-dim softmax) have no gradient.

use candle_core::{DType, Module, Result, Storage, Tensor, D};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::{blas, simd};

/// `nn.Linear`: names `weight` (`[out, in]`) and `bias`, candle's
/// initialisation; the product goes through [`blas::linear`].
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// `relu(forward(x))` in one pass over the output.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        blas::linear_relu(x, &self.weight, Some(&self.bias))
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        blas::linear(x, &self.weight, Some(&self.bias))
    }
}

pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(Linear { weight: l.weight().clone(), bias: l.bias().expect("candle_nn::linear has a bias").clone() })
}

/// A 1×1 convolution (`nn.Conv2d(c_in, c_out, 1)`: `weight` `[out, in, 1, 1]`
/// and `bias`) as one matrix product per image.
#[derive(Debug, Clone)]
pub struct Pointwise {
    weight: Tensor,
    bias: Tensor,
}

impl Pointwise {
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        let c = candle_nn::conv2d(c_in, c_out, 1, Default::default(), vb)?;
        let bias = c.bias().expect("candle_nn::conv2d has a bias").clone();
        Ok(Self { weight: c.weight().reshape((c_out, c_in))?, bias })
    }
}

impl Module for Pointwise {
    /// `[B, C_in, H, W]` → `[B, C_out, H, W]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let y = blas::matmul(&self.weight, &x.reshape((b, c, h * w))?)?;
        y.broadcast_add(&self.bias.reshape(((), 1))?)?.reshape((b, (), h, w))
    }
}

/// `nn.LayerNorm` (eps 1e-5), names `weight` and `bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train || !x.is_contiguous() {
            candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, 1e-5)
        } else {
            candle_nn::ops::layer_norm(x, &self.weight, &self.bias, 1e-5)
        }
    }

    /// `forward(x + y)`: at inference on the CPU in one pass over the rows,
    /// without the sum as a tensor of its own.
    pub fn forward_residual(&self, x: &Tensor, y: &Tensor, train: bool) -> Result<Tensor> {
        let fits = x.dims() == y.dims() && x.rank() > 0 && x.dim(x.rank() - 1)? == self.weight.elem_count();
        if train || !fits || !x.device().is_cpu() || x.dtype() != DType::F32 || y.dtype() != DType::F32 {
            return self.forward(&(x + y)?, train);
        }
        let d = self.weight.elem_count();
        let (x, y) = (x.contiguous()?, y.contiguous()?);
        let (gamma, beta) = (self.weight.to_vec1::<f32>()?, self.bias.to_vec1::<f32>()?);
        let (xs, xl) = x.storage_and_layout();
        let (ys, yl) = y.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ys)) = (&*xs, &*ys) else {
            return self.forward(&(&x + &y)?, train);
        };
        let n = x.elem_count();
        let (xv, yv) =
            (&xs.as_slice::<f32>()?[xl.start_offset()..][..n], &ys.as_slice::<f32>()?[yl.start_offset()..][..n]);
        let mut out = vec![0f32; n];
        out.par_chunks_mut(d * 16).zip(xv.par_chunks(d * 16).zip(yv.par_chunks(d * 16))).for_each(|(o, (a, b))| {
            for ((o, a), b) in o.chunks_exact_mut(d).zip(a.chunks_exact(d)).zip(b.chunks_exact(d)) {
                residual_norm_row(o, a, b, &gamma, &beta);
            }
        });
        Tensor::from_vec(out, x.dims(), x.device())
    }
}

simd::dispatch! {
    /// `out = LayerNorm(a + b)` for one row (eps 1e-5, biased variance, as PyTorch).
    fn residual_norm_row(out: &mut [f32], a: &[f32], b: &[f32], gamma: &[f32], beta: &[f32]) -> () {
        const LANES: usize = 8;
        let len = out.len();
        let split = len - len % LANES;
        let mut sum = [0f32; LANES];
        let lanes = out[..split].chunks_exact_mut(LANES).zip(a.chunks_exact(LANES)).zip(b.chunks_exact(LANES));
        for ((o, x), y) in lanes {
            for l in 0..LANES {
                o[l] = x[l] + y[l];
                sum[l] += o[l];
            }
        }
        let mut rest = 0f32;
        for j in split..len {
            out[j] = a[j] + b[j];
            rest += out[j];
        }
        let mean = (sum.iter().sum::<f32>() + rest) / len as f32;
        let mut squares = [0f32; LANES];
        for o in out[..split].chunks_exact(LANES) {
            for l in 0..LANES {
                squares[l] += (o[l] - mean) * (o[l] - mean);
            }
        }
        let rest: f32 = out[split..].iter().map(|o| (o - mean) * (o - mean)).sum();
        let inv_std = 1.0 / ((squares.iter().sum::<f32>() + rest) / len as f32 + 1e-5).sqrt();
        for ((o, g), b) in out.iter_mut().zip(gamma).zip(beta) {
            *o = (*o - mean) * inv_std * g + b;
        }
    }
}

pub fn softmax_last_dim(x: &Tensor, train: bool) -> Result<Tensor> {
    if train {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

pub fn dropout(x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        candle_nn::ops::dropout(x, p as f32)
    } else {
        Ok(x.clone())
    }
}

/// `Sequential(Linear, SiLU, Linear)`: names `0` and `2`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc0: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(in_dim: usize, hidden: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc0: linear(in_dim, hidden, vb.pp("0"))?, fc2: linear(hidden, out_dim, vb.pp("2"))? })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc0.forward(x)?.silu()?)
    }
}
