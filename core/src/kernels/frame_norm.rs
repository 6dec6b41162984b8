//! GroupNorm with one group over each frame of `[B, T, C, H, W]` on its own
//! (the tokenizer's `CausalNormalize`), optionally followed by SiLU, as one
//! op forward and one backward. Composed of tensor ops, the pair makes about
//! eight passes over the activations forward and twenty backward, each with
//! its own allocation; fused, whole-frame tokenizer training runs a fifth
//! faster.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::blas::OutPtr;

const EPS: f64 = 1e-6;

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
    let y = rows.apply_op3(&weight.contiguous()?, &bias.contiguous()?, FusedNorm { silu })?;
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

/// `[R, C, N]` rows of frames, contiguous: what both ops read.
struct Rows<'a> {
    x: &'a [f32],
    r: usize,
    c: usize,
    n: usize,
}

impl<'a> Rows<'a> {
    fn of(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<Self> {
        let &[r, c, n] = l.dims() else { candle_core::bail!("{op}: input {:?} is not [frames, C, H·W]", l.dims()) };
        let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{op}: input not contiguous") };
        Ok(Self { x: &s.as_slice::<f32>()?[start..end], r, c, n })
    }

    /// Frame `row`'s values, channel `ch`.
    fn channel(&self, row: usize, ch: usize) -> &'a [f32] {
        &self.x[(row * self.c + ch) * self.n..][..self.n]
    }

    /// Each frame's mean and `1 / sqrt(var + eps)`, from f64 sums.
    fn stats(&self) -> Vec<(f32, f32)> {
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
                (mean as f32, (1.0 / (var + EPS).sqrt()) as f32)
            })
            .collect()
    }
}

fn sigmoid(a: f32) -> f32 {
    1.0 / (1.0 + (-a).exp())
}

struct FusedNorm {
    silu: bool,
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
        let gamma = &s2.as_slice::<f32>()?[l2.start_offset()..][..x.c];
        let beta = &s3.as_slice::<f32>()?[l3.start_offset()..][..x.c];
        let stats = x.stats();
        let mut out = vec![0f32; x.r * x.c * x.n];
        out.par_chunks_mut(x.n).enumerate().for_each(|(i, y)| {
            let (row, ch) = (i / x.c, i % x.c);
            let (mean, inv) = stats[row];
            let (scale, shift) = (inv * gamma[ch], beta[ch] - mean * inv * gamma[ch]);
            for (y, &v) in y.iter_mut().zip(x.channel(row, ch)) {
                let a = v * scale + shift;
                *y = if self.silu { a * sigmoid(a) } else { a };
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
        let all = x.apply_op3_no_bwd(&grad.contiguous()?, &affine, &FusedNormGrad { silu: self.silu })?;
        let size = r * c * n;
        let dx = all.narrow(0, 0, size)?.reshape((r, c, n))?;
        Ok((Some(dx), Some(all.narrow(0, size, c)?), Some(all.narrow(0, size + c, c)?)))
    }
}

/// The gradients of [`FusedNorm`]: with `x̂` the normalised input, `a = γ·x̂ + β`
/// and `dy` the incoming gradient through the SiLU,
/// `dγ = Σ dy·x̂`, `dβ = Σ dy` and, per frame of `N` values,
/// `dx = inv · (γ·dy − mean(γ·dy) − x̂ · mean(γ·dy·x̂))`.
/// Returns `[dx (R·C·N), dγ (C), dβ (C)]` flat.
struct FusedNormGrad {
    silu: bool,
}

impl FusedNormGrad {
    /// `dL/da` from `dL/dy` at pre-activation `a`.
    fn through_silu(&self, g: f32, a: f32) -> f32 {
        match self.silu {
            true => {
                let s = sigmoid(a);
                g * s * (1.0 + a * (1.0 - s))
            }
            false => g,
        }
    }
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
        let affine = &s3.as_slice::<f32>()?[l3.start_offset()..][..2 * x.c];
        let (gamma, beta) = affine.split_at(x.c);
        let (r, c, n) = (x.r, x.c, x.n);
        let stats = x.stats();
        // Per (frame, channel): Σ dy·x̂ and Σ dy, in f64.
        let sums: Vec<(f64, f64)> = (0..r * c)
            .into_par_iter()
            .map(|i| {
                let (row, ch) = (i / c, i % c);
                let (mean, inv) = stats[row];
                let (mut dyx, mut dy) = (0f64, 0f64);
                for (&v, &gv) in x.channel(row, ch).iter().zip(g.channel(row, ch)) {
                    let xh = (v - mean) * inv;
                    let d = self.through_silu(gv, gamma[ch] * xh + beta[ch]);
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
            .map(|row| {
                let (a, b) = row
                    .iter()
                    .zip(gamma)
                    .fold((0.0, 0.0), |(a, b), ((dyx, dy), &gm)| (a + gm as f64 * dy, b + gm as f64 * dyx));
                ((a / count) as f32, (b / count) as f32)
            })
            .collect();
        let size = r * c * n;
        let mut out = vec![0f32; size + 2 * c];
        let dx = OutPtr(out.as_mut_ptr());
        (0..r * c).into_par_iter().for_each(|i| {
            let dx = &dx;
            let (row, ch) = (i / c, i % c);
            let ((mean, inv), (m_dy, m_dyx)) = (stats[row], frame_means[row]);
            // SAFETY: (frame, channel) `i` writes only its own N values.
            let out = unsafe { std::slice::from_raw_parts_mut(dx.0.add(i * n), n) };
            for ((o, &v), &gv) in out.iter_mut().zip(x.channel(row, ch)).zip(g.channel(row, ch)) {
                let xh = (v - mean) * inv;
                let d = self.through_silu(gv, gamma[ch] * xh + beta[ch]);
                *o = inv * (gamma[ch] * d - m_dy - xh * m_dyx);
            }
        });
        for ch in 0..c {
            let (dyx, dy) = (0..r).fold((0.0, 0.0), |(a, b), row| (a + sums[row * c + ch].0, b + sums[row * c + ch].1));
            out[size + ch] = dyx as f32;
            out[size + c + ch] = dy as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from(size + 2 * c)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;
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
            assert!(max_diff(&ours, &theirs) < 1e-5, "silu {silu}: {}", max_diff(&ours, &theirs));
            let g1 = (&ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (&theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &weight, &bias] {
                let (a, b) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
                assert_eq!(a.dims(), v.dims());
                let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                assert!(max_diff(a, b) < 1e-4 * scale.max(1.0), "silu {silu}: {}", max_diff(a, b));
            }
        }
    }
}
