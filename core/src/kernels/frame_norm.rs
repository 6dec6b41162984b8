//! GroupNorm as one op forward and one backward: with one group over each
//! frame of `[B, T, C, H, W]` on its own (the tokenizer's `CausalNormalize`,
//! optionally followed by SiLU), or with G groups over `[B, C, H, W]` (the
//! policy backbone's, trained from scratch, optionally followed by ReLU).
//! Composed of tensor ops, the pair makes about eight passes over the
//! activations forward and twenty backward, each with its own allocation;
//! fused, whole-frame tokenizer training runs a fifth faster.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::blas::OutPtr;
use super::values;

const EPS: f64 = 1e-6;

/// GroupNorm of `x` `[B, C, H, W]` with `groups` groups, eps `eps`, then the
/// per-channel `weight` and `bias`, then ReLU when `relu`. The fused op
/// (with its gradient) for f32 on the CPU; candle-nn's elsewhere.
pub fn group_norm(x: &Tensor, groups: usize, weight: &Tensor, bias: &Tensor, eps: f64, relu: bool) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let on_cpu = [x, weight, bias].iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if !on_cpu || groups == 0 || !c.is_multiple_of(groups) || weight.dims() != [c] || bias.dims() != [c] {
        let gn = candle_nn::GroupNorm::new(weight.clone(), bias.clone(), c, groups, eps)?;
        let y = candle_core::Module::forward(&gn, x)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let rows = x.contiguous()?.reshape((b * groups, c / groups, h * w))?;
    let activation = if relu { Activation::Relu } else { Activation::None };
    let y = rows.apply_op3(&weight.contiguous()?, &bias.contiguous()?, FusedNorm { activation, eps })?;
    y.reshape((b, c, h, w))
}

/// `x` `[B, T, C, H, W]` normalised per frame (eps 1e-6), scaled by `weight`
/// and shifted by `bias` per channel, then SiLU when `silu`. The fused op
/// (with its gradient) for f32 on the CPU; candle's ops elsewhere.
pub fn frame_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, silu: bool) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let on_cpu = [x, weight, bias].iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if !on_cpu || weight.dims() != [c] || bias.dims() != [c] {
        let y = composed(x, weight, bias)?;
        return if silu { y.silu() } else { Ok(y) };
    }
    let rows = x.contiguous()?.reshape((b * t, c, h * w))?;
    let activation = if silu { Activation::Silu } else { Activation::None };
    let y = rows.apply_op3(&weight.contiguous()?, &bias.contiguous()?, FusedNorm { activation, eps: EPS })?;
    y.reshape((b, t, c, h, w))
}

/// The same normalisation in candle's tensor ops (other devices, and the
/// reference the tests hold the fused op to).
fn composed(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let flat = x.reshape((b * t, c * h * w))?;
    let mean = flat.mean_keepdim(1)?;
    let centred = flat.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(1)?;
    let normed = centred.broadcast_div(&(var + EPS)?.sqrt()?)?.reshape((b * t, c, h * w))?;
    let y = normed.broadcast_mul(&weight.reshape((c, 1))?)?.broadcast_add(&bias.reshape((c, 1))?)?;
    y.reshape((b, t, c, h, w))
}

/// `[R, C, N]` rows of frames (or groups), contiguous: what both ops read.
/// The affine has `groups · C` channels: row `r` takes its `(r mod groups)`-th run of `C`.
struct Rows<'a> {
    x: &'a [f32],
    r: usize,
    c: usize,
    n: usize,
}

impl<'a> Rows<'a> {
    fn of(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<Self> {
        let &[r, c, n] = l.dims() else { candle_core::bail!("{op}: input {:?} is not [frames, C, H·W]", l.dims()) };
        Ok(Self { x: values(s, l, op)?, r, c, n })
    }

    /// Frame `row`'s values, channel `ch`.
    fn channel(&self, row: usize, ch: usize) -> &'a [f32] {
        &self.x[(row * self.c + ch) * self.n..][..self.n]
    }

    /// Each frame's mean and `1 / sqrt(var + eps)`, from f64 sums.
    fn stats(&self, eps: f64) -> Vec<(f32, f32)> {
        let sums: Vec<(f64, f64)> = (0..self.r * self.c)
            .into_par_iter()
            .map(|i| {
                let v = self.channel(i / self.c, i % self.c);
                // f64 lanes: E[x²] − mean² then loses nothing that matters.
                let (mut s, mut q) = ([0f64; 4], [0f64; 4]);
                let chunks = v.chunks_exact(4);
                let tail = chunks.remainder();
                for ch in chunks {
                    for l in 0..4 {
                        let a = ch[l] as f64;
                        s[l] += a;
                        q[l] += a * a;
                    }
                }
                let (mut s64, mut q64) = (s.iter().sum::<f64>(), q.iter().sum::<f64>());
                for &a in tail {
                    s64 += a as f64;
                    q64 += a as f64 * a as f64;
                }
                (s64, q64)
            })
            .collect();
        let count = (self.c * self.n) as f64;
        sums.chunks(self.c)
            .map(|row| {
                let (s, q) = row.iter().fold((0.0, 0.0), |(a, b), (s, q)| (a + s, b + q));
                let mean = s / count;
                let var = (q / count - mean * mean).max(0.0);
                (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
            })
            .collect()
    }
}

fn sigmoid(a: f32) -> f32 {
    1.0 / (1.0 + (-a).exp())
}

/// What follows the norm's affine.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Activation {
    None,
    Relu,
    Silu,
}

impl Activation {
    fn apply(self, a: f32) -> f32 {
        match self {
            Activation::None => a,
            Activation::Relu => a.max(0.0),
            Activation::Silu => a * sigmoid(a),
        }
    }

    /// `dL/da` from `dL/dy` at pre-activation `a`.
    fn grad(self, g: f32, a: f32) -> f32 {
        match self {
            Activation::None => g,
            Activation::Relu if a > 0.0 => g,
            Activation::Relu => 0.0,
            Activation::Silu => {
                let s = sigmoid(a);
                g * s * (1.0 + a * (1.0 - s))
            }
        }
    }
}

struct FusedNorm {
    activation: Activation,
    eps: f64,
}

/// The affine's channel count, a whole number of rows' channels.
fn affine_len(l: &Layout, c: usize, op: &str) -> Result<usize> {
    let len = l.shape().elem_count();
    if len == 0 || !len.is_multiple_of(c) {
        candle_core::bail!("{op}: {len} affine values for rows of {c} channels");
    }
    Ok(len)
}

impl CustomOp3 for FusedNorm {
    fn name(&self) -> &'static str {
        "causal-norm"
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
        let x = Rows::of(s1, l1, "causal-norm")?;
        let channels = affine_len(l2, x.c, "causal-norm")?;
        let gamma = &s2.as_slice::<f32>()?[l2.start_offset()..][..channels];
        let beta = &s3.as_slice::<f32>()?[l3.start_offset()..][..channels];
        let groups = channels / x.c;
        let stats = x.stats(self.eps);
        let mut out = vec![0f32; x.r * x.c * x.n];
        out.par_chunks_mut(x.n).enumerate().for_each(|(i, y)| {
            let (row, ch) = (i / x.c, i % x.c);
            let a = (row % groups) * x.c + ch;
            let (mean, inv) = stats[row];
            let (scale, shift) = (inv * gamma[a], beta[a] - mean * inv * gamma[a]);
            for (y, &v) in y.iter_mut().zip(x.channel(row, ch)) {
                *y = self.activation.apply(v * scale + shift);
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(l1.dims())))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (r, c, n) = x.dims3()?;
        let affine = Tensor::cat(&[weight, bias], 0)?;
        let grad_op = FusedNormGrad { activation: self.activation, eps: self.eps };
        let all = x.apply_op3_no_bwd(&grad.contiguous()?, &affine, &grad_op)?;
        let (size, channels) = (r * c * n, weight.elem_count());
        let dx = all.narrow(0, 0, size)?.reshape((r, c, n))?;
        Ok((Some(dx), Some(all.narrow(0, size, channels)?), Some(all.narrow(0, size + channels, channels)?)))
    }
}

/// The gradients of [`FusedNorm`]: with `x̂` the normalised input, `a = γ·x̂ + β`
/// and `dy` the incoming gradient through the activation,
/// `dγ = Σ dy·x̂`, `dβ = Σ dy` and, per frame of `N` values,
/// `dx = inv · (γ·dy − mean(γ·dy) − x̂ · mean(γ·dy·x̂))`.
/// Returns `[dx (R·C·N), dγ (groups·C), dβ (groups·C)]` flat.
struct FusedNormGrad {
    activation: Activation,
    eps: f64,
}

impl CustomOp3 for FusedNormGrad {
    fn name(&self) -> &'static str {
        "causal-norm-grad"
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
        let x = Rows::of(s1, l1, "causal-norm-grad")?;
        let g = Rows::of(s2, l2, "causal-norm-grad")?;
        let (r, c, n) = (x.r, x.c, x.n);
        let channels = affine_len(l3, 2 * c, "causal-norm-grad")? / 2;
        let affine = &s3.as_slice::<f32>()?[l3.start_offset()..][..2 * channels];
        let (gamma, beta) = affine.split_at(channels);
        let groups = channels / c;
        let stats = x.stats(self.eps);
        // Per (frame, channel): Σ dy·x̂ and Σ dy, in f64.
        let sums: Vec<(f64, f64)> = (0..r * c)
            .into_par_iter()
            .map(|i| {
                let (row, ch) = (i / c, i % c);
                let a = (row % groups) * c + ch;
                let (mean, inv) = stats[row];
                let (mut dyx, mut dy) = (0f64, 0f64);
                for (&v, &gv) in x.channel(row, ch).iter().zip(g.channel(row, ch)) {
                    let xh = (v - mean) * inv;
                    let d = self.activation.grad(gv, gamma[a] * xh + beta[a]);
                    dyx += (d * xh) as f64;
                    dy += d as f64;
                }
                (dyx, dy)
            })
            .collect();
        let count = (c * n) as f64;
        // Per frame: mean(γ·dy) and mean(γ·dy·x̂).
        let frame_means: Vec<(f32, f32)> = sums
            .chunks(c)
            .enumerate()
            .map(|(row, sums)| {
                let gamma = &gamma[(row % groups) * c..][..c];
                let (a, b) = sums
                    .iter()
                    .zip(gamma)
                    .fold((0.0, 0.0), |(a, b), ((dyx, dy), &gm)| (a + gm as f64 * dy, b + gm as f64 * dyx));
                ((a / count) as f32, (b / count) as f32)
            })
            .collect();
        let size = r * c * n;
        let mut out = vec![0f32; size + 2 * channels];
        let dx = OutPtr(out.as_mut_ptr());
        (0..r * c).into_par_iter().for_each(|i| {
            let dx = &dx;
            let (row, ch) = (i / c, i % c);
            let a = (row % groups) * c + ch;
            let ((mean, inv), (m_dy, m_dyx)) = (stats[row], frame_means[row]);
            // SAFETY: (frame, channel) `i` writes only its own N values.
            let out = unsafe { std::slice::from_raw_parts_mut(dx.0.add(i * n), n) };
            for ((o, &v), &gv) in out.iter_mut().zip(x.channel(row, ch)).zip(g.channel(row, ch)) {
                let xh = (v - mean) * inv;
                let d = self.activation.grad(gv, gamma[a] * xh + beta[a]);
                *o = inv * (gamma[a] * d - m_dy - xh * m_dyx);
            }
        });
        for (row, sums) in sums.chunks(c).enumerate() {
            for (ch, (dyx, dy)) in sums.iter().enumerate() {
                let a = (row % groups) * c + ch;
                out[size + a] += *dyx as f32;
                out[size + channels + a] += *dy as f32;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(size + 2 * channels)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::assert_same;
    use candle_core::{Device, Var};

    #[test]
    fn fused_norm_and_its_gradients_match_the_composed_ops() {
        let dev = Device::Cpu;
        let var = |t: Tensor| Var::from_tensor(&t).unwrap();
        // An offset and a spread, as activations have.
        let x = var((Tensor::randn(0f32, 3f32, (2, 3, 5, 4, 6), &dev).unwrap() + 1.5).unwrap());
        let weight = var(Tensor::randn(1f32, 0.5f32, 5, &dev).unwrap());
        let bias = var(Tensor::randn(0f32, 0.5f32, 5, &dev).unwrap());
        let probe = Tensor::randn(0f32, 1f32, (2, 3, 5, 4, 6), &dev).unwrap();
        for silu in [false, true] {
            let ours = frame_norm(x.as_tensor(), weight.as_tensor(), bias.as_tensor(), silu).unwrap();
            let mut theirs = composed(x.as_tensor(), weight.as_tensor(), bias.as_tensor()).unwrap();
            if silu {
                theirs = theirs.silu().unwrap();
            }
            assert_same(&ours, &theirs, &probe, &[&x, &weight, &bias], &format!("silu {silu}"));
        }
    }

    #[test]
    fn fused_group_norm_and_its_gradients_match_candle_nn() {
        let dev = Device::Cpu;
        let var = |t: Tensor| Var::from_tensor(&t).unwrap();
        let x = var((Tensor::randn(0f32, 3f32, (3, 8, 5, 7), &dev).unwrap() + 1.5).unwrap());
        let weight = var(Tensor::randn(1f32, 0.5f32, 8, &dev).unwrap());
        let bias = var(Tensor::randn(0f32, 0.5f32, 8, &dev).unwrap());
        let probe = Tensor::randn(0f32, 1f32, (3, 8, 5, 7), &dev).unwrap();
        for (groups, relu) in [(1, false), (2, false), (4, false), (2, true)] {
            let ours = group_norm(x.as_tensor(), groups, weight.as_tensor(), bias.as_tensor(), 1e-5, relu).unwrap();
            let gn = candle_nn::GroupNorm::new(weight.as_tensor().clone(), bias.as_tensor().clone(), 8, groups, 1e-5);
            let mut theirs = candle_core::Module::forward(&gn.unwrap(), x.as_tensor()).unwrap();
            if relu {
                theirs = theirs.relu().unwrap();
            }
            assert_same(&ours, &theirs, &probe, &[&x, &weight, &bias], &format!("{groups} groups, relu {relu}"));
        }
    }
}
