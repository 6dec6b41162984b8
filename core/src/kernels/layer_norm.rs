//! `nn.LayerNorm` (eps 1e-5) over the last dimension, and the residual sum
//! before it in one pass over the rows at inference: the policy's post-norm
//! layers add and normalise after every sub-layer, and the sum as a tensor
//! of its own was one more allocation and pass per sub-layer. In training,
//! one op forward and one backward.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use multiversion::multiversion;

use super::{gradient_free, values};

/// `LayerNorm(x)` with `weight` and `bias`: candle's fused op where no
/// gradient is wanted and `x` is contiguous, ours (with its gradient) for
/// f32 on the CPU, candle's composed one otherwise.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if gradient_free(&[x, weight, bias]) && x.is_contiguous() {
        candle_nn::ops::layer_norm(x, weight, bias, 1e-5)
    } else if fits_fused(x, weight, bias) {
        fused_layer_norm(x, weight, bias)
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

/// `LayerNorm` over the last dimension as one op forward and one backward,
/// for training: candle's own fused op has no gradient, and its composed
/// one makes nine passes over the activations forward, with an allocation
/// each, and more backward.
fn fused_layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let d = weight.elem_count();
    let rows = x.contiguous()?.reshape(((), d))?;
    rows.apply_op3(&weight.contiguous()?, &bias.contiguous()?, RowNorm)?.reshape(x.dims())
}

/// Whether [`fused_layer_norm`] can run: f32 on the CPU, the affine as long as the rows.
fn fits_fused(x: &Tensor, weight: &Tensor, bias: &Tensor) -> bool {
    let d = weight.elem_count();
    let cpu_f32 = [x, weight, bias].iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    cpu_f32 && d > 0 && x.rank() > 0 && x.dims()[x.rank() - 1] == d && bias.elem_count() == d
}

/// A row's mean and `1 / sqrt(var + eps)` (biased variance, as PyTorch).
fn row_stats(x: &[f32]) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = lane_sum(x, |v| v) / n;
    let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + EPS).sqrt())
}

/// `Σ f(xᵢ)` in eight independent lanes, so that it vectorises.
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let rest: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    for c in chunks {
        for l in 0..8 {
            acc[l] += f(c[l]);
        }
    }
    acc.iter().sum::<f32>() + rest
}

const EPS: f32 = 1e-5;

/// Rows per parallel task: enough work to pay for the task.
fn rows_per_task(d: usize) -> usize {
    (4096 / d).max(1)
}

/// `[R, d]` rows normalised, times `weight`, plus `bias` (both `[d]`).
struct RowNorm;

impl CustomOp3 for RowNorm {
    fn name(&self) -> &'static str {
        "row-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) =
            (values(s1, l1, "layer-norm")?, values(s2, l2, "layer-norm")?, values(s3, l3, "layer-norm")?);
        let d = gamma.len();
        let chunk = rows_per_task(d) * d;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(chunk).zip(x.par_chunks(chunk)).for_each(|(o, x)| {
            for (o, x) in o.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
                let (mean, inv) = row_stats(x);
                for (((o, &v), &g), &b) in o.iter_mut().zip(x).zip(gamma).zip(beta) {
                    *o = (v - mean) * inv * g + b;
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(l1.dims())))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = weight.elem_count();
        let all = x.apply_op3_no_bwd(&grad.contiguous()?, weight, &RowNormGrad)?;
        let size = x.elem_count();
        let dx = all.narrow(0, 0, size)?.reshape(x.dims())?;
        Ok((Some(dx), Some(all.narrow(0, size, d)?), Some(all.narrow(0, size + d, d)?)))
    }
}

/// The gradients of [`RowNorm`]: with `x̂` a row normalised and `dy` its
/// incoming gradient, `dγ = Σ dy·x̂` and `dβ = Σ dy` over the rows, and per
/// row `dx = inv · (γ·dy − mean(γ·dy) − x̂ · mean(γ·dy·x̂))`.
/// Returns `[dx (R·d), dγ (d), dβ (d)]` flat.
struct RowNormGrad;

impl CustomOp3 for RowNormGrad {
    fn name(&self) -> &'static str {
        "row-layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = "layer-norm-grad";
        let (x, dy, gamma) = (values(s1, l1, op)?, values(s2, l2, op)?, values(s3, l3, op)?);
        let d = gamma.len();
        if dy.len() != x.len() || !x.len().is_multiple_of(d) {
            candle_core::bail!("{op}: {} values, {} gradients, rows of {d}", x.len(), dy.len());
        }
        let size = x.len();
        let mut out = vec![0f32; size + 2 * d];
        let (dx, affine) = out.split_at_mut(size);
        let chunk = rows_per_task(d) * d;
        // Each task's Σ dy·x̂ and Σ dy over its rows, then summed.
        let sums = dx
            .par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk).zip(dy.par_chunks(chunk)))
            .map(|(dx, (x, dy))| {
                let mut sums = vec![0f32; 2 * d];
                let (dgamma, dbeta) = sums.split_at_mut(d);
                for ((dx, x), dy) in dx.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(dy.chunks_exact(d)) {
                    let (mean, inv) = row_stats(x);
                    let (mut m_dy, mut m_dyx) = (0f32, 0f32);
                    for j in 0..d {
                        let xh = (x[j] - mean) * inv;
                        let gd = gamma[j] * dy[j];
                        m_dy += gd;
                        m_dyx += gd * xh;
                        dgamma[j] += dy[j] * xh;
                        dbeta[j] += dy[j];
                    }
                    let (m_dy, m_dyx) = (m_dy / d as f32, m_dyx / d as f32);
                    for j in 0..d {
                        let xh = (x[j] - mean) * inv;
                        dx[j] = inv * (gamma[j] * dy[j] - m_dy - xh * m_dyx);
                    }
                }
                sums
            })
            .reduce(
                || vec![0f32; 2 * d],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                    a
                },
            );
        affine.copy_from_slice(&sums);
        Ok((CpuStorage::F32(out), Shape::from(size + 2 * d)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::assert_same;
    use candle_core::{Device, Var};

    #[test]
    fn fused_layer_norm_and_its_gradients_match_the_composed_ops() {
        let dev = Device::Cpu;
        let var = |t: Tensor| Var::from_tensor(&t).unwrap();
        // Rows of 20 (not a multiple of the 8 lanes), an offset and a spread.
        let x = var((Tensor::randn(0f32, 3f32, (3, 7, 20), &dev).unwrap() + 1.5).unwrap());
        let weight = var(Tensor::randn(1f32, 0.5f32, 20, &dev).unwrap());
        let bias = var(Tensor::randn(0f32, 0.5f32, 20, &dev).unwrap());
        let probe = Tensor::randn(0f32, 1f32, (3, 7, 20), &dev).unwrap();
        let (xt, w, b) = (x.as_tensor(), weight.as_tensor(), bias.as_tensor());
        let ours = layer_norm(xt, w, b).unwrap();
        assert!(ours.track_op(), "the gradient path ran");
        let theirs = candle_nn::ops::layer_norm_slow(xt, w, b, 1e-5).unwrap();
        assert_same(&ours, &theirs, &probe, &[&x, &weight, &bias], "layer norm");
        // A strided input (a transposed view) is normalised along its own last dimension.
        let t = x.as_tensor().transpose(0, 1).unwrap();
        let theirs = candle_nn::ops::layer_norm_slow(&t, w, b, 1e-5).unwrap();
        assert_same(
            &layer_norm(&t, w, b).unwrap(),
            &theirs,
            &probe.transpose(0, 1).unwrap(),
            &[&x, &weight],
            "strided",
        );
    }
}
