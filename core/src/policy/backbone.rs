//! ResNet-18 up to layer4, names following torchvision under
//! `model.backbones.0.0.body`. Its BatchNorm is frozen (DETR's
//! `FrozenBatchNorm2d`: statistics and affine are buffers, eps 1e-5) as in the
//! paper, or GroupNorm for training from scratch ([`BackboneNorm`]).

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::config::BackboneNorm;

const BN_EPS: f64 = 1e-5;

/// Names of the backbone's frozen BatchNorm buffers: never handed to the
/// optimiser. (GroupNorm's affine, under the same names, trains.)
pub fn is_frozen(name: &str, norm: BackboneNorm) -> bool {
    norm == BackboneNorm::FrozenBatchNorm
        && name.contains(".body.")
        && (name.contains(".bn") || name.contains("downsample.1"))
}

/// A convolution of the backbone: trainable ([`ConvBn`]) or folded for
/// inference ([`FoldedConv`]).
pub trait Conv {
    /// The convolution (and its normalisation), then ReLU when `relu`.
    fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor>;
}

/// A bias-free convolution followed by its normalisation.
#[derive(Debug, Clone)]
pub struct ConvBn {
    weight: Tensor,
    norm: Norm,
    stride: usize,
    padding: usize,
}

#[derive(Debug, Clone)]
enum Norm {
    /// Folded into the convolution at every forward, so its weight still trains.
    Frozen {
        gamma: Tensor,
        beta: Tensor,
        mean: Tensor,
        var: Tensor,
    },
    Group(GroupNorm),
}

/// A [`ConvBn`] for weights that no longer change: a frozen BatchNorm folded
/// once into the kernel and a bias; a GroupNorm kept after the convolution.
#[derive(Debug, Clone)]
pub struct FoldedConv {
    weight: Tensor,
    bias: Option<Tensor>,
    group_norm: Option<GroupNorm>,
    stride: usize,
    padding: usize,
}

impl ConvBn {
    fn new(shape: ConvShape, norm: BackboneNorm, conv: VarBuilder, bn: VarBuilder) -> Result<Self> {
        let ConvShape { c_in, c_out, k, stride } = shape;
        let fan_in = (c_in * k * k) as f64;
        let init = Init::Randn { mean: 0.0, stdev: (2.0 / fan_in).sqrt() };
        let weight = conv.get_with_hints((c_out, c_in, k, k), "weight", init)?;
        let norm = match norm {
            BackboneNorm::FrozenBatchNorm => Norm::Frozen {
                gamma: bn.get_with_hints(c_out, "weight", Init::Const(1.0))?,
                beta: bn.get_with_hints(c_out, "bias", Init::Const(0.0))?,
                mean: bn.get_with_hints(c_out, "running_mean", Init::Const(0.0))?,
                var: bn.get_with_hints(c_out, "running_var", Init::Const(1.0))?,
            },
            BackboneNorm::GroupNorm => Norm::Group(GroupNorm {
                weight: bn.get_with_hints(c_out, "weight", Init::Const(1.0))?,
                bias: bn.get_with_hints(c_out, "bias", Init::Const(0.0))?,
                groups: groups(c_out),
            }),
        };
        Ok(Self { weight, norm, stride, padding: k / 2 })
    }

    fn fold(&self) -> Result<FoldedConv> {
        let (stride, padding) = (self.stride, self.padding);
        match &self.norm {
            Norm::Frozen { gamma, beta, mean, var } => {
                // Detached: the statistics are constants, as in DETR.
                let scale = (gamma.detach() * (var.detach() + BN_EPS)?.sqrt()?.recip()?)?;
                let bias = (beta.detach() - (mean.detach() * &scale)?)?;
                let weight = self.weight.broadcast_mul(&scale.reshape(((), 1, 1, 1))?)?;
                Ok(FoldedConv { weight, bias: Some(bias), group_norm: None, stride, padding })
            }
            Norm::Group(gn) => Ok(FoldedConv {
                weight: self.weight.clone(),
                bias: None,
                group_norm: Some(gn.clone()),
                stride,
                padding,
            }),
        }
    }
}

/// GroupNorm with a per-channel affine, through the fused kernel.
#[derive(Debug, Clone)]
struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
}

impl GroupNorm {
    /// The norm, then ReLU when `relu`, in one pass.
    fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        crate::kernels::group_norm(x, self.groups, &self.weight, &self.bias, BN_EPS, relu)
    }
}

/// One group per 16 channels (Diffusion Policy's choice), or one group where
/// 16 does not divide the channels.
fn groups(channels: usize) -> usize {
    if channels.is_multiple_of(16) {
        channels / 16
    } else {
        1
    }
}

#[derive(Debug, Clone, Copy)]
struct ConvShape {
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
}

impl Conv for ConvBn {
    fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        self.fold()?.forward(x, relu)
    }
}

impl Conv for FoldedConv {
    fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let Some(gn) = &self.group_norm else {
            return crate::kernels::conv2d(x, &self.weight, self.bias.as_ref(), relu, self.padding, self.stride);
        };
        let y = crate::kernels::conv2d(x, &self.weight, None, false, self.padding, self.stride)?;
        gn.forward(&y, relu)
    }
}

#[derive(Debug, Clone)]
pub struct BasicBlock<C> {
    conv1: C,
    conv2: C,
    downsample: Option<C>,
}

impl BasicBlock<ConvBn> {
    fn new(c_in: usize, c_out: usize, stride: usize, norm: BackboneNorm, vb: VarBuilder) -> Result<Self> {
        let shape = |c_in, k, stride| ConvShape { c_in, c_out, k, stride };
        let conv1 = ConvBn::new(shape(c_in, 3, stride), norm, vb.pp("conv1"), vb.pp("bn1"))?;
        let conv2 = ConvBn::new(shape(c_out, 3, 1), norm, vb.pp("conv2"), vb.pp("bn2"))?;
        let downsample = if stride != 1 || c_in != c_out {
            Some(ConvBn::new(shape(c_in, 1, stride), norm, vb.pp("downsample.0"), vb.pp("downsample.1"))?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, downsample })
    }

    fn fold(&self) -> Result<BasicBlock<FoldedConv>> {
        Ok(BasicBlock {
            conv1: self.conv1.fold()?,
            conv2: self.conv2.fold()?,
            downsample: self.downsample.as_ref().map(ConvBn::fold).transpose()?,
        })
    }
}

impl<C: Conv> BasicBlock<C> {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(x, true)?, false)?;
        let skip = match &self.downsample {
            Some(d) => d.forward(x, false)?,
            None => x.clone(),
        };
        crate::kernels::add_relu(&y, &skip)
    }
}

/// ResNet-18 body: `[B, 3, H, W]` (ImageNet-normalised) → `[B, 8·width, H/32, W/32]`.
#[derive(Debug, Clone)]
pub struct ResNet18<C = ConvBn> {
    stem: C,
    layers: Vec<Vec<BasicBlock<C>>>,
}

/// The backbone for inference: every frozen BatchNorm folded into its
/// convolution once (11 M weights that were scaled again at every encode).
pub type FrozenResNet18 = ResNet18<FoldedConv>;

impl ResNet18 {
    pub fn new(width: usize, norm: BackboneNorm, vb: VarBuilder) -> Result<Self> {
        let stem_shape = ConvShape { c_in: 3, c_out: width, k: 7, stride: 2 };
        let stem = ConvBn::new(stem_shape, norm, vb.pp("conv1"), vb.pp("bn1"))?;
        let mut layers = Vec::new();
        let mut c_in = width;
        for (i, mult) in [1, 2, 4, 8].into_iter().enumerate() {
            let c_out = width * mult;
            let stride = if i == 0 { 1 } else { 2 };
            let vb = vb.pp(format!("layer{}", i + 1));
            let blocks = vec![
                BasicBlock::new(c_in, c_out, stride, norm, vb.pp("0"))?,
                BasicBlock::new(c_out, c_out, 1, norm, vb.pp("1"))?,
            ];
            layers.push(blocks);
            c_in = c_out;
        }
        Ok(Self { stem, layers })
    }

    /// For weights that no longer change.
    pub fn freeze(&self) -> Result<FrozenResNet18> {
        let layers = self.layers.iter().map(|l| l.iter().map(BasicBlock::fold).collect()).collect::<Result<_>>()?;
        Ok(ResNet18 { stem: self.stem.fold()?, layers })
    }
}

impl<C: Conv> ResNet18<C> {
    fn body(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.stem.forward(x, true)?;
        let mut x = crate::kernels::max_pool_3x3_stride_2(&x)?;
        for layer in &self.layers {
            for block in layer {
                x = block.forward(&x)?;
            }
        }
        Ok(x)
    }
}

impl ModuleT for ResNet18 {
    /// No layer of the backbone acts differently in training (no dropout,
    /// and its norms are frozen or per-image).
    fn forward_t(&self, x: &Tensor, _train: bool) -> Result<Tensor> {
        self.body(x)
    }
}

impl Module for FrozenResNet18 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.body(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn feature_std(norm: BackboneNorm) -> f32 {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let net = ResNet18::new(16, norm, crate::seeded::var_builder(&varmap, 1, DType::F32, &dev)).unwrap();
        let x = Tensor::randn(0f32, 1f32, (2, 3, 120, 160), &dev).unwrap();
        let y = net.forward_t(&x, false).unwrap().flatten_all().unwrap();
        let mean = y.mean_all().unwrap();
        y.broadcast_sub(&mean).unwrap().sqr().unwrap().mean_all().unwrap().sqrt().unwrap().to_scalar().unwrap()
    }

    /// Why GroupNorm from scratch: frozen BatchNorm at its initial buffers is
    /// the identity, and every residual block adds its branch's variance.
    #[test]
    fn from_scratch_frozen_batch_norm_features_grow_and_group_norm_ones_do_not() {
        let (frozen, group) = (feature_std(BackboneNorm::FrozenBatchNorm), feature_std(BackboneNorm::GroupNorm));
        eprintln!("layer4 feature std at initialisation: frozen BatchNorm {frozen:.2}, GroupNorm {group:.2}");
        assert!(group < 3.0, "GroupNorm features: std {group}");
        assert!(frozen > 3.0 * group, "frozen BatchNorm features: std {frozen} (GroupNorm {group})");
    }
}
