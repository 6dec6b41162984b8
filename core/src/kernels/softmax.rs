//! Softmax over the last dimension as one op forward and one backward, for
//! training's attention: candle's fused softmax has no gradient, and its
//! composed one (max, subtract, exp, sum, divide) makes five passes forward
//! with an allocation each, and more backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use multiversion::multiversion;
use rayon::prelude::*;

use super::attention::exp_shifted;
use super::{gradient_free, values};

/// Softmax over the last dimension: candle's fused op where no gradient is
/// wanted, ours (with its gradient) for f32 on the CPU, candle's composed
/// one elsewhere.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if gradient_free(&[x]) {
        candle_nn::ops::softmax_last_dim(x)
    } else if x.device().is_cpu() && x.dtype() == DType::F32 && x.rank() > 0 {
        x.contiguous()?.apply_op1(Softmax)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// A contiguous operand's values and its row length.
fn rows<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<(&'a [f32], usize)> {
    let len = *l.dims().last().unwrap_or(&1);
    Ok((values(s, l, op)?, len.max(1)))
}

/// Rows per parallel task.
fn rows_per_task(len: usize) -> usize {
    (4096 / len).max(1)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, len) = rows(s, l, "softmax")?;
        let mut out = x.to_vec();
        out.par_chunks_mut(rows_per_task(len) * len).for_each(|rows| softmax_rows(rows, len));
        Ok((CpuStorage::F32(out), Shape::from(l.dims())))
    }

    /// `dx = y · (dy − Σ dy·y)` per row.
    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(y.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxGrad)?))
    }
}

/// Each `len`-long row of `rows` replaced by its softmax; compiled also for
/// AVX2 + FMA and picked at run time.
#[multiversion(targets("x86_64+avx2+fma"))]
fn softmax_rows(rows: &mut [f32], len: usize) {
    for row in rows.chunks_exact_mut(len) {
        let inv = exp_shifted(row);
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

struct SoftmaxGrad;

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "softmax-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let ((y, len), (dy, _)) = (rows(s1, l1, "softmax-grad")?, rows(s2, l2, "softmax-grad")?);
        if y.len() != dy.len() {
            candle_core::bail!("softmax-grad: {} outputs, {} gradients", y.len(), dy.len());
        }
        let mut out = vec![0f32; y.len()];
        let chunk = rows_per_task(len) * len;
        out.par_chunks_mut(chunk).zip(y.par_chunks(chunk).zip(dy.par_chunks(chunk))).for_each(|(o, (y, dy))| {
            for ((o, y), dy) in o.chunks_exact_mut(len).zip(y.chunks_exact(len)).zip(dy.chunks_exact(len)) {
                let dot = super::attention::dot(y, dy);
                for ((o, &y), &g) in o.iter_mut().zip(y).zip(dy) {
                    *o = y * (g - dot);
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(l1.dims())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::assert_same;
    use candle_core::{Device, Var};

    #[test]
    fn fused_softmax_and_its_gradient_match_the_composed_ops() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 3f32, (2, 3, 5, 19), &dev).unwrap()).unwrap();
        // A causal mask's -inf entries weigh exactly 0 and pass no gradient.
        let mask: Vec<f32> = (0..5 * 19).map(|i| if i % 19 > 14 + i / 19 { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (5, 19), &dev).unwrap();
        let scores = x.as_tensor().broadcast_add(&mask).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (2, 3, 5, 19), &dev).unwrap();
        let ours = softmax_last_dim(&scores).unwrap();
        assert!(ours.track_op(), "the gradient path ran");
        let theirs = candle_nn::ops::softmax(&scores, D::Minus1).unwrap();
        assert_same(&ours, &theirs, &probe, &[&x], "softmax");
    }
}
