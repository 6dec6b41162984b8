//! Small layers shared by the backbone and the transformer; their products
//! and norms go through [`crate::kernels`].

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::kernels::{self, blas};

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

    /// `forward(x + y)`, without the sum as a tensor of its own where it can.
    pub fn forward_residual(&self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        kernels::residual_layer_norm(x, y, &self.weight, &self.bias)
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        kernels::layer_norm(x, &self.weight, &self.bias)
    }
}

/// Dropout with probability `p` in training, none otherwise.
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
    kernels::dropout(x, if train { p } else { 0.0 })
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
