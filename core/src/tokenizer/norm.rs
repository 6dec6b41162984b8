//! `CausalNormalize` (GroupNorm with one group, each frame on its own) and
//! the SiLU that follows it in the residual blocks; the fused op that
//! computes both is [`kernels::frame_norm`].

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::kernels;

/// `CausalNormalize` with one group: GroupNorm over (C, H, W) of each frame
/// separately, which keeps it causal. eps 1e-6.
#[derive(Debug, Clone)]
pub struct CausalNorm {
    weight: Tensor,
    bias: Tensor,
}

impl CausalNorm {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("norm");
        let weight = vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    /// `x` `[B, T, C, H, W]`, normalised per frame, then scaled and shifted
    /// per channel.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }

    /// `silu(forward(x))`.
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }

    fn apply(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        kernels::frame_norm(x, &self.weight, &self.bias, silu)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;
    use candle_core::Device;

    #[test]
    fn each_frame_is_normalised_on_its_own() {
        let dev = Device::Cpu;
        let x = (Tensor::randn(0f32, 3f32, (2, 3, 5, 4, 6), &dev).unwrap() + 1.5).unwrap();
        let norm = CausalNorm {
            weight: Tensor::randn(1f32, 0.5f32, 5, &dev).unwrap(),
            bias: Tensor::randn(0f32, 0.5f32, 5, &dev).unwrap(),
        };
        // A frame's output ignores the other frames.
        let y = norm.forward(&x).unwrap();
        let changed = x.narrow(1, 1, 2).unwrap();
        let other = Tensor::cat(&[&x.narrow(1, 0, 1).unwrap(), &(changed * 4.0).unwrap()], 1).unwrap();
        let y2 = norm.forward(&other).unwrap();
        assert_eq!(max_diff(&y.narrow(1, 0, 1).unwrap(), &y2.narrow(1, 0, 1).unwrap()), 0.0);
        assert!(max_diff(&norm.forward_silu(&x).unwrap(), &y.silu().unwrap()) < 1e-5);
    }
}
