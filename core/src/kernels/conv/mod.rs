//! 2-D convolution as gathered patches (im2col) times the kernel matrix, for
//! the backbone and the tokenizer, in training and inference alike.
//!
//! candle's own CPU convolution multiplies through the slow `gemm` path, and
//! its gradient is a naive transposed convolution that is wrong when height
//! and width need different output paddings (a stride-2 convolution of an
//! 80×120 map). Here the patches are gathered by a native loop, their
//! gradient scatters back (col2im, the exact adjoint), and the product goes
//! through [`crate::kernels::blas`]. With BLAS, inference and training both
//! gather the patches band by band into a buffer that stays in cache
//! ([`forward_bands`], [`trained`]); the whole patch matrix is built only
//! where candle's product stands in for BLAS.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use crate::kernels::blas::{self, Bias, OutPtr};
use crate::kernels::values;

mod trained;

/// `x` `[B, C, H, W]` convolved with `w` `[C_out, C, k, k]` (zero padding,
/// square kernel and stride), plus `bias` `[C_out]`, then ReLU when `relu`:
/// the bias and the ReLU ride on the product ([`blas::with_bias`]).
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    relu: bool,
    padding: usize,
    stride: usize,
) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (c_out, c_w, k, k2) = w.dims4()?;
    if c_w != c || k != k2 {
        candle_core::bail!("conv2d: kernel {:?} does not fit input {:?}", w.dims(), x.dims());
    }
    if let Some(t) = bias.filter(|t| t.dims() != [c_out]) {
        candle_core::bail!("conv2d: bias {:?} does not fit {c_out} channels", t.dims());
    }
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        let mut y = x.conv2d(w, padding, stride, 1, 1)?;
        if let Some(bias) = bias {
            y = y.broadcast_add(&bias.reshape((1, c_out, 1, 1))?)?;
        }
        return if relu { y.relu() } else { Ok(y) };
    }
    let geometry = Patches { c, h, w: wd, k, stride, padding };
    let (oh, ow) = geometry.output()?;
    let kernel = w.reshape((c_out, c * k * k))?;
    let tracked = x.track_op() || w.track_op() || bias.is_some_and(|b| b.track_op());
    if blas::sgemm().is_some() {
        let (x, kernel) = (x.contiguous()?, kernel.contiguous()?);
        return match tracked {
            false => banded(&x, &kernel, bias, relu, geometry, (b, c_out, oh, ow)),
            true => trained::conv2d(&x, &kernel, bias, relu, geometry),
        };
    }
    let patches = x.contiguous()?.apply_op1(geometry)?;
    let y = match bias {
        Some(bias) => blas::with_bias(&kernel, &patches, bias, Bias::PerRow, relu)?,
        None if relu => blas::matmul(&kernel, &patches)?.relu()?,
        None => blas::matmul(&kernel, &patches)?,
    };
    y.reshape((b, c_out, oh, ow))
}

/// Patch values per band: about 4 MB, so that a band's patches are still in
/// cache when its product reads them.
const BAND_VALUES: usize = 1 << 20;

/// Output rows per band of an `oh × ow` output whose patches have
/// `patch_rows` (`C·k·k`) values each: a band's patches stay under
/// [`BAND_VALUES`], and an image has at least `spread` bands where it has
/// the rows (training passes 1). Public for `foresight bench products`.
pub fn rows_per_band(patch_rows: usize, (oh, ow): (usize, usize), spread: usize) -> usize {
    (BAND_VALUES / patch_rows.max(1) / ow.max(1)).clamp(1, oh.div_ceil(spread.max(1)).max(1))
}

/// The convolution where no gradient is needed, through [`forward_bands`].
fn banded(
    x: &Tensor,
    kernel: &Tensor,
    bias: Option<&Tensor>,
    relu: bool,
    g: Patches,
    (b, c_out, oh, ow): (usize, usize, usize, usize),
) -> Result<Tensor> {
    let bias = bias.map(|t| t.to_vec1::<f32>()).transpose()?;
    let (xs, xl) = x.storage_and_layout();
    let (ks, kl) = kernel.storage_and_layout();
    let (Storage::Cpu(xs), Storage::Cpu(ks)) = (&*xs, &*ks) else {
        candle_core::bail!("conv2d: the input is not on the CPU");
    };
    let image = values(xs, xl, "conv2d")?;
    let weights = values(ks, kl, "conv2d")?;
    // Bands for every thread: inference often convolves a single image.
    let per_band = g.rows_per_band(rayon::current_num_threads());
    let out = forward_bands(image, weights, bias.as_deref(), relu, g, per_band);
    Tensor::from_vec(out, (b, c_out, oh, ow), x.device())
}

/// `image` `[B, C, H, W]` convolved with `weights` `[C_out, C·k·k]`, plus
/// `bias`, then ReLU when `relu`, in bands of `per_band` output rows: each band's
/// patches are gathered into a buffer of its task and multiplied at once,
/// instead of a patch matrix nine images large written to memory and read
/// back (44 MB for the backbone's first layer at 480×640).
fn forward_bands(
    image: &[f32],
    weights: &[f32],
    bias: Option<&[f32]>,
    relu: bool,
    g: Patches,
    per_band: usize,
) -> Vec<f32> {
    let sgemm = blas::sgemm().expect("checked by the caller");
    let (oh, ow) = g.output().expect("checked by the caller");
    let ckk = g.c * g.k * g.k;
    let (b, c_out) = (image.len() / (g.c * g.h * g.w), weights.len() / ckk);
    let bands: Vec<(usize, std::ops::Range<usize>)> =
        (0..b).flat_map(|i| (0..oh).step_by(per_band).map(move |y0| (i, y0..(y0 + per_band).min(oh)))).collect();
    let plane = oh * ow;
    let mut out = vec![0f32; b * c_out * plane];
    let c = OutPtr(out.as_mut_ptr());
    bands.par_iter().for_each_init(Vec::new, |patches, (i, rows)| {
        let c = &c;
        let pixels = rows.len() * ow;
        g.gather_band(&image[i * g.c * g.h * g.w..][..g.c * g.h * g.w], rows.clone(), patches);
        // SAFETY: this band's columns of item `i`'s output rows are written
        // by this task alone; the operands' extents were checked above.
        let band = unsafe { c.0.add(i * c_out * plane + rows.start * ow) };
        let row = |ch: usize| unsafe { std::slice::from_raw_parts_mut(band.add(ch * plane), pixels) };
        if let Some(bias) = bias {
            (0..c_out).for_each(|ch| row(ch).fill(bias[ch]));
        }
        let n = |x: usize| x as i32;
        unsafe {
            sgemm(
                blas::ROW_MAJOR,
                blas::NO_TRANS,
                blas::NO_TRANS,
                n(c_out),
                n(pixels),
                n(ckk),
                1.0,
                weights.as_ptr(),
                n(ckk),
                patches.as_ptr(),
                n(pixels),
                1.0,
                band,
                n(plane),
            );
        }
        if relu {
            (0..c_out).for_each(|ch| row(ch).iter_mut().for_each(|y| *y = y.max(0.0)));
        }
    });
    out
}

/// im2col: `[B, C, H, W]` → `[B, C·k·k, OH·OW]`, rows ordered like the
/// kernel's `[C, k, k]`.
#[derive(Debug, Clone, Copy)]
struct Patches {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
}

impl Patches {
    fn output(&self) -> Result<(usize, usize)> {
        let (hp, wp) = (self.h + 2 * self.padding, self.w + 2 * self.padding);
        if self.stride == 0 || hp < self.k || wp < self.k {
            candle_core::bail!("conv2d: a {0}×{0} kernel does not fit a {1}×{2} input", self.k, self.h, self.w);
        }
        Ok(((hp - self.k) / self.stride + 1, (wp - self.k) / self.stride + 1))
    }

    /// [`rows_per_band`] of this convolution.
    fn rows_per_band(&self, spread: usize) -> usize {
        let output = self.output().expect("checked when the op was built");
        rows_per_band(self.c * self.k * self.k, output, spread)
    }

    /// Output columns `ox` whose input column `ox·s + d − p` lies inside the image.
    fn inside(&self, d: usize, size: usize, out: usize) -> std::ops::Range<usize> {
        let (s, p) = (self.stride, self.padding);
        let lo = p.saturating_sub(d).div_ceil(s);
        let hi = if size + p > d { ((size + p - d - 1) / s + 1).min(out) } else { 0 };
        lo.min(hi)..hi
    }

    /// Calls `f(dy·k + dx, oy, ox range, y, dx)` for every in-image run of
    /// one channel in the output rows `band`: `patch[dy·k + dx][oy·OW + ox]
    /// ↔ image[y·W + ox·s + dx − p]`.
    fn runs_in(
        &self,
        band: std::ops::Range<usize>,
        mut f: impl FnMut(usize, usize, std::ops::Range<usize>, usize, usize),
    ) {
        let (oh, ow) = self.output().expect("checked when the op was built");
        let (k, s, p) = (self.k, self.stride, self.padding);
        for dy in 0..k {
            let inside = self.inside(dy, self.h, oh);
            let rows = inside.start.max(band.start)..inside.end.min(band.end);
            for dx in 0..k {
                let cols = self.inside(dx, self.w, ow);
                if cols.is_empty() {
                    continue;
                }
                let row = dy * k + dx;
                for oy in rows.clone() {
                    let y = oy * s + dy - p;
                    f(row, oy, cols.clone(), y, dx);
                }
            }
        }
    }
}

impl Patches {
    /// The patches of output rows `band` of one channel (`src` `[H, W]`)
    /// into `dst` `[k·k, band·OW]`, which holds zeros (the padding).
    fn gather(&self, src: &[f32], band: std::ops::Range<usize>, dst: &mut [f32]) {
        let (_, ow) = self.output().expect("checked when the op was built");
        let (s, p, y0, pixels) = (self.stride, self.padding, band.start, band.len() * ow);
        if s > 1 && self.k > s && !band.is_empty() {
            return self.gather_phases(src, band, dst);
        }
        self.runs_in(band, |row, oy, cols, y, dx| {
            let d = &mut dst[row * pixels + (oy - y0) * ow..][cols.clone()];
            let line = &src[y * self.w..][..self.w];
            let first = cols.start * s + dx - p;
            if s == 1 {
                d.copy_from_slice(&line[first..first + d.len()]);
            } else {
                // Iterated, not indexed: no bounds check per value.
                d.iter_mut().zip(line[first..].iter().step_by(s)).for_each(|(v, x)| *v = *x);
            }
        });
    }

    /// [`Self::gather`] for a strided kernel wider than its stride (the
    /// stem's 7×7/2, the 3×3/2 convolutions), whose runs read every input
    /// row several times: each row of the band is split once into its `s`
    /// phases (columns `r`, `r + s`, …), and every run is then a contiguous
    /// copy instead of a strided one. The stem's strided runs had been 4 %
    /// of a training step.
    fn gather_phases(&self, src: &[f32], band: std::ops::Range<usize>, dst: &mut [f32]) {
        let (_, ow) = self.output().expect("checked when the op was built");
        let (s, p, w, y0, pixels) = (self.stride, self.padding, self.w, band.start, band.len() * ow);
        // The input rows the band reads, each as `s` phases of `wr` columns.
        let lo = (band.start * s).saturating_sub(p).min(self.h);
        let hi = ((band.end - 1) * s + self.k).saturating_sub(p).min(self.h).max(lo);
        let wr = w.div_ceil(s);
        let mut phases = vec![0f32; (hi - lo) * s * wr];
        for (line, split) in src[lo * w..hi * w].chunks_exact(w).zip(phases.chunks_exact_mut(s * wr)) {
            for (r, phase) in split.chunks_exact_mut(wr).enumerate() {
                phase.iter_mut().zip(line.iter().skip(r).step_by(s)).for_each(|(v, x)| *v = *x);
            }
        }
        self.runs_in(band, |row, oy, cols, y, dx| {
            let d = &mut dst[row * pixels + (oy - y0) * ow..][cols.clone()];
            let first = cols.start * s + dx - p;
            let phase = &phases[((y - lo) * s + first % s) * wr..][..wr];
            d.copy_from_slice(&phase[first / s..][..d.len()]);
        });
    }
}

impl Patches {
    /// All channels' patches of output rows `band` of one image (`src`
    /// `[C, H, W]`) into `patches` `[C·k·k, band·OW]`, zeros where the
    /// kernel overhangs the image.
    fn gather_band(&self, src: &[f32], band: std::ops::Range<usize>, patches: &mut Vec<f32>) {
        let (_, ow) = self.output().expect("checked when the op was built");
        let per_channel = self.k * self.k * band.len() * ow;
        patches.clear();
        patches.resize(self.c * per_channel, 0.0);
        let channel = self.h * self.w;
        for (src, dst) in src.chunks_exact(channel).zip(patches.chunks_exact_mut(per_channel)) {
            self.gather(src, band.clone(), dst);
        }
    }

    /// [`Self::gather`]'s adjoint: the patches of output rows `band` of one
    /// channel (`src` `[k·k, band·OW]`) added back into its pixels (`dst`
    /// `[H, W]`).
    fn scatter(&self, src: &[f32], band: std::ops::Range<usize>, dst: &mut [f32]) {
        let (_, ow) = self.output().expect("checked when the op was built");
        let (s, p, y0, pixels) = (self.stride, self.padding, band.start, band.len() * ow);
        self.runs_in(band, |row, oy, cols, y, dx| {
            let d = &src[row * pixels + (oy - y0) * ow..][cols.clone()];
            let line = &mut dst[y * self.w..][..self.w];
            let first = cols.start * s + dx - p;
            if s == 1 {
                line[first..first + d.len()].iter_mut().zip(d).for_each(|(x, v)| *x += v);
            } else {
                line[first..].iter_mut().step_by(s).zip(d).for_each(|(x, v)| *x += v);
            }
        });
    }
}

impl CustomOp1 for Patches {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(storage, layout, "im2col")?;
        let b = layout.dims()[0];
        let (oh, ow) = self.output()?;
        let (kk, plane) = (self.k * self.k, self.h * self.w);
        // Zeros are the padding: only in-image runs are written.
        let mut out = vec![0f32; b * self.c * kk * oh * ow];
        out.par_chunks_mut(kk * oh * ow).zip(x.par_chunks(plane)).for_each(|(dst, src)| self.gather(src, 0..oh, dst));
        Ok((CpuStorage::F32(out), Shape::from((b, self.c * kk, oh * ow))))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Scatter(*self))?))
    }
}

/// col2im, im2col's adjoint: every patch value added back to its pixel.
struct Scatter(Patches);

impl CustomOp1 for Scatter {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let patches = values(storage, layout, "col2im")?;
        let b = layout.dims()[0];
        let (oh, ow) = g.output()?;
        let (kk, plane) = (g.k * g.k, g.h * g.w);
        let mut out = vec![0f32; b * g.c * plane];
        out.par_chunks_mut(plane)
            .zip(patches.par_chunks(kk * oh * ow))
            .for_each(|(dst, src)| g.scatter(src, 0..oh, dst));
        Ok((CpuStorage::F32(out), Shape::from((b, g.c, g.h, g.w))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;
    use candle_core::{Device, Var};

    pub(super) const CASES: [(usize, usize, usize, usize, usize); 7] = [
        (5, 8, 3, 1, 2),
        (10, 15, 3, 1, 2),
        (30, 40, 1, 0, 2),
        (9, 12, 7, 3, 2),
        (6, 7, 3, 1, 1),
        (4, 4, 3, 0, 1),
        (3, 5, 3, 2, 3),
    ];

    #[test]
    fn matches_candles_convolution() {
        let dev = Device::Cpu;
        for (h, w, k, p, s) in CASES {
            let x = Tensor::randn(0f32, 1f32, (2, 3, h, w), &dev).unwrap();
            let kernel = Tensor::randn(0f32, 1f32, (4, 3, k, k), &dev).unwrap();
            let want = x.conv2d(&kernel, p, s, 1, 1).unwrap();
            let got = conv2d(&x, &kernel, None, false, p, s).unwrap();
            assert_eq!(got.dims(), want.dims(), "{h}×{w} k{k} p{p} s{s}");
            assert!(max_diff(&got, &want) < 1e-4, "{h}×{w} k{k} p{p} s{s}");
            let bias = Tensor::randn(0f32, 1f32, 4, &dev).unwrap();
            let want = want.broadcast_add(&bias.reshape((1, 4, 1, 1)).unwrap()).unwrap().relu().unwrap();
            let got = conv2d(&x, &kernel, Some(&bias), true, p, s).unwrap();
            assert!(max_diff(&got, &want) < 1e-4, "bias, relu: {h}×{w} k{k} p{p} s{s}");
            // A variable input takes the training path (whole patch matrix).
            let var = Var::from_tensor(&x).unwrap();
            let got = conv2d(var.as_tensor(), &kernel, Some(&bias), true, p, s).unwrap();
            assert!(max_diff(&got, &want) < 1e-4, "tracked: {h}×{w} k{k} p{p} s{s}");
            // A bias that does not fit is named, on either path.
            let wrong = Tensor::zeros(3, DType::F32, &dev).unwrap();
            for input in [&x, var.as_tensor()] {
                let e = conv2d(input, &kernel, Some(&wrong), false, p, s).unwrap_err().to_string();
                assert!(e.contains("bias [3]") && e.contains("4 channels"), "{e}");
            }
        }
    }

    /// ⟨im2col(x), y⟩ = ⟨x, col2im(y)⟩ for every x and y: the gradient is the adjoint.
    #[test]
    fn the_gradient_is_the_exact_adjoint() {
        let dev = Device::Cpu;
        for (h, w, k, p, s) in CASES {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1f32, (2, 3, h, w), &dev).unwrap()).unwrap();
            let g = Patches { c: 3, h, w, k, stride: s, padding: p };
            let patches = x.as_tensor().apply_op1(g).unwrap();
            let y = Tensor::randn(0f32, 1f32, patches.dims(), &dev).unwrap();
            let lhs = (&patches * &y).unwrap().sum_all().unwrap();
            let grads = lhs.backward().unwrap();
            let gx = grads.get(x.as_tensor()).unwrap();
            assert_eq!(gx.dims(), x.dims());
            let rhs = (x.as_tensor() * gx).unwrap().sum_all().unwrap();
            let (l, r) = (lhs.to_scalar::<f32>().unwrap(), rhs.to_scalar::<f32>().unwrap());
            assert!((l - r).abs() < 1e-3 * (1.0 + l.abs()), "{h}×{w} k{k} p{p} s{s}: {l} vs {r}");
        }
    }

    #[test]
    fn kernel_gradient_matches_candles_where_candle_is_right() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1f32, (2, 3, 6, 7), &dev).unwrap();
        let kernel = Var::from_tensor(&Tensor::randn(0f32, 1f32, (4, 3, 3, 3), &dev).unwrap()).unwrap();
        let bias = Var::from_tensor(&Tensor::randn(0f32, 1f32, 4, &dev).unwrap()).unwrap();
        let ours = conv2d(&x, kernel.as_tensor(), Some(bias.as_tensor()), true, 1, 1).unwrap();
        let ours = ours.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let theirs = x.conv2d(kernel.as_tensor(), 1, 1, 1, 1).unwrap();
        let theirs = theirs.broadcast_add(&bias.as_tensor().reshape((1, 4, 1, 1)).unwrap()).unwrap().relu().unwrap();
        let theirs = theirs.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&kernel, &bias] {
            assert!(max_diff(ours.get(v.as_tensor()).unwrap(), theirs.get(v.as_tensor()).unwrap()) < 1e-2);
        }
    }
}
