//! `nn.LayerNorm` (eps 1e-5) over the last dimension, and the residual sum
//! before it in one pass over the rows at inference: the policy's post-norm
//! layers add and normalise after every sub-layer, and the sum as a tensor
//! of its own was one more allocation and pass per sub-layer.

use candle_core::{DType, Result, Storage, Tensor};
use rayon::prelude::*;

use multiversion::multiversion;

use super::gradient_free;

/// `LayerNorm(x)` with `weight` and `bias`: candle's fused op where no
/// gradient is wanted and `x` is contiguous, its composed one otherwise.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if gradient_free(&[x, weight, bias]) && x.is_contiguous() {
        candle_nn::ops::layer_norm(x, weight, bias, 1e-5)
    } else {
        candle_nn::ops::layer_norm_slow(x, weight, bias, 1e-5)
    }
}

/// `layer_norm(x + y)`; on the CPU without a gradient, one pass per row.
pub fn residual_layer_norm(x: &Tensor, y: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let d = weight.elem_count();
    let fits = x.dims() == y.dims() && x.rank() > 0 && x.dim(x.rank() - 1)? == d;
    let f32_cpu = [x, y].iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if !fits || !f32_cpu || !gradient_free(&[x, y, weight, bias]) {
        return layer_norm(&(x + y)?, weight, bias);
    }
    let (x, y) = (x.contiguous()?, y.contiguous()?);
    let (gamma, beta) = (weight.to_vec1::<f32>()?, bias.to_vec1::<f32>()?);
    let (xs, xl) = x.storage_and_layout();
    let (ys, yl) = y.storage_and_layout();
    let (Storage::Cpu(xs), Storage::Cpu(ys)) = (&*xs, &*ys) else {
        return layer_norm(&(&x + &y)?, weight, bias);
    };
    let n = x.elem_count();
    let (xv, yv) = (&xs.as_slice::<f32>()?[xl.start_offset()..][..n], &ys.as_slice::<f32>()?[yl.start_offset()..][..n]);
    let mut out = vec![0f32; n];
    out.par_chunks_mut(d * 16).zip(xv.par_chunks(d * 16).zip(yv.par_chunks(d * 16))).for_each(|(o, (a, b))| {
        for ((o, a), b) in o.chunks_exact_mut(d).zip(a.chunks_exact(d)).zip(b.chunks_exact(d)) {
            residual_norm_row(o, a, b, &gamma, &beta);
        }
    });
    Tensor::from_vec(out, x.dims(), x.device())
}

/// `out = LayerNorm(a + b)` for one row (eps 1e-5, biased variance, as
/// PyTorch); compiled also for AVX2 + FMA and picked at run time.
#[multiversion(targets("x86_64+avx2+fma"))]
fn residual_norm_row(out: &mut [f32], a: &[f32], b: &[f32], gamma: &[f32], beta: &[f32]) {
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
