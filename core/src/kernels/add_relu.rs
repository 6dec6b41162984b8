//! `relu(a + b)`, a residual block's end, as one op forward and one
//! backward: composed, the sum, the ReLU and the ReLU's gradient (a
//! comparison, a conversion and a product) are a tensor and a pass each.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::values;

/// `relu(a + b)` for two tensors of one shape.
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let cpu_f32 = [a, b].iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if !cpu_f32 || a.dims() != b.dims() {
        return (a + b)?.relu();
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
}

const CHUNK: usize = 1 << 14;

struct AddRelu;

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (values(s1, l1, "add-relu")?, values(s2, l2, "add-relu")?);
        let mut out = vec![0f32; a.len()];
        out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK))).for_each(|(o, (a, b))| {
            o.iter_mut().zip(a.iter().zip(b)).for_each(|(o, (a, b))| *o = (a + b).max(0.0));
        });
        Ok((CpuStorage::F32(out), Shape::from(l1.dims())))
    }

    /// Both inputs get the gradient where the output is positive.
    fn bwd(&self, _a: &Tensor, _b: &Tensor, out: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = where_positive(&grad.contiguous()?, out)?;
        Ok((Some(g.clone()), Some(g)))
    }
}

/// `grad` where `out` (of the same shape) is positive, else 0: the gradient
/// through a ReLU from its output.
pub fn where_positive(grad: &Tensor, out: &Tensor) -> Result<Tensor> {
    if grad.dims() != out.dims() {
        candle_core::bail!("where-positive: a gradient {:?} for an output {:?}", grad.dims(), out.dims());
    }
    grad.contiguous()?.apply_op1_no_bwd(&WherePositive(out.contiguous()?))
}

/// The gradient where the held output is positive, else 0.
struct WherePositive(Tensor);

impl CustomOp1 for WherePositive {
    fn name(&self) -> &'static str {
        "add-relu-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = values(s, l, "add-relu")?;
        let (os, ol) = self.0.storage_and_layout();
        let candle_core::Storage::Cpu(os) = &*os else { candle_core::bail!("add-relu: the output is not on the CPU") };
        let out = values(os, ol, "add-relu")?;
        let mut dx = vec![0f32; g.len()];
        dx.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK).zip(out.par_chunks(CHUNK))).for_each(|(d, (g, o))| {
            d.iter_mut().zip(g.iter().zip(o)).for_each(|(d, (g, o))| *d = if *o > 0.0 { *g } else { 0.0 });
        });
        Ok((CpuStorage::F32(dx), Shape::from(l.dims())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::assert_same;
    use candle_core::{Device, Var};

    #[test]
    fn add_relu_and_its_gradients_match_the_composed_ops() {
        let dev = Device::Cpu;
        let var = || Var::from_tensor(&Tensor::randn(0f32, 1f32, (3, 4, 50), &dev).unwrap()).unwrap();
        let (a, b) = (var(), var());
        let probe = Tensor::randn(0f32, 1f32, (3, 4, 50), &dev).unwrap();
        let ours = add_relu(a.as_tensor(), b.as_tensor()).unwrap();
        let theirs = (a.as_tensor() + b.as_tensor()).unwrap().relu().unwrap();
        assert_same(&ours, &theirs, &probe, &[&a, &b], "add-relu");
    }
}
