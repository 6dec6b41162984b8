//! The convolution that training differentiates, as one op forward and one
//! backward, so that no patch matrix lives in the autograd graph.
//!
//! Built from im2col, a product and col2im as three ops, a training step
//! wrote every convolution's whole patch matrix to memory, kept it for the
//! backward pass, then wrote its gradient as large again, which candle's
//! backward pass added into a fresh zero tensor before col2im read it back:
//! about a quarter of the shipped recipe's step (`perf`, 2026-12-25). Here
//! the forward pass is inference's band loop ([`super::forward_bands`]), and
//! the backward pass gathers each band's patches again into a buffer that
//! stays in cache, for the kernel's gradient, and scatters each band's patch
//! gradient straight into the input's.

use std::borrow::Cow;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::{forward_bands, Patches};
use crate::kernels::blas;
use crate::kernels::values;

/// `x` `[B, C, H, W]` convolved with `kernel` `[C_out, C·k·k]` (both
/// contiguous), plus `bias` `[C_out]` (checked by the caller), then ReLU
/// when `relu`.
pub(super) fn conv2d(x: &Tensor, kernel: &Tensor, bias: Option<&Tensor>, relu: bool, g: Patches) -> Result<Tensor> {
    // Bands as large as `BAND_VALUES` allows, however many threads there
    // are: the same bands give the same sums, so that a batch split over
    // threads has the whole batch's gradients. (Bands cut for the threads
    // had given the parts outputs a rounding apart, and a max-pool picked
    // another pixel where two were that close.)
    let op = TrainedConv { g, c_out: kernel.dim(0)?, relu, per_band: g.rows_per_band(1) };
    op.apply(x, kernel, bias)
}

#[derive(Debug, Clone, Copy)]
struct TrainedConv {
    g: Patches,
    c_out: usize,
    relu: bool,
    /// Output rows per band, forward and backward.
    per_band: usize,
}

impl TrainedConv {
    fn apply(self, x: &Tensor, kernel: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        match bias {
            Some(b) => x.apply_op3(kernel, &b.contiguous()?, self),
            None => x.apply_op2(kernel, self),
        }
    }
}

/// One batch item's share of the backward pass.
struct Item<'a> {
    /// Its input `[C, H, W]`.
    x: &'a [f32],
    /// Its output's gradient `[C_out, OH·OW]`, through the ReLU.
    grad: &'a [f32],
    /// Its input's gradient, where wanted.
    dx: Option<&'a mut [f32]>,
}

/// The gradients the backward pass was asked for.
struct Grads {
    x: Option<Vec<f32>>,
    kernel: Option<Vec<f32>>,
    bias: Option<Vec<f32>>,
}

impl TrainedConv {
    fn forward(&self, x: &[f32], kernel: &[f32], bias: Option<&[f32]>) -> Result<(CpuStorage, Shape)> {
        let g = self.g;
        let (oh, ow) = g.output()?;
        let image = g.c * g.h * g.w;
        if kernel.len() != self.c_out * g.c * g.k * g.k || !x.len().is_multiple_of(image) {
            candle_core::bail!("conv2d: operands of {} and {} values do not fit {g:?}", x.len(), kernel.len());
        }
        let b = x.len() / image;
        let out = forward_bands(x, kernel, bias, self.relu, g, self.per_band);
        Ok((CpuStorage::F32(out), Shape::from((b, self.c_out, oh, ow))))
    }

    /// The gradients of the inputs in `want` (x, kernel, bias) given the
    /// output `y` and its gradient.
    fn backward(&self, x: &[f32], kernel: &[f32], y: &[f32], grad: &[f32], want: [bool; 3]) -> Result<Grads> {
        let (g, c_out) = (self.g, self.c_out);
        let (oh, ow) = g.output()?;
        let (plane, ckk, image) = (oh * ow, g.c * g.k * g.k, g.c * g.h * g.w);
        let b = x.len() / image;
        if grad.len() != b * c_out * plane || y.len() != grad.len() {
            candle_core::bail!("conv2d backward: a gradient of {} values for {b}×{c_out}×{oh}×{ow}", grad.len());
        }
        // Through the ReLU first: it passed what came out positive.
        let grad: Cow<[f32]> = match self.relu {
            true => grad.iter().zip(y).map(|(&d, &y)| if y > 0.0 { d } else { 0.0 }).collect(),
            false => Cow::Borrowed(grad),
        };
        let bias = want[2].then(|| {
            let mut sum = vec![0f32; c_out];
            for item in grad.chunks_exact(c_out * plane) {
                sum.iter_mut().zip(item.chunks_exact(plane)).for_each(|(s, row)| *s += row.iter().sum::<f32>());
            }
            sum
        });
        let [want_x, want_kernel, _] = want;
        let mut dx = if want_x { vec![0f32; b * image] } else { Vec::new() };
        let items: Vec<Option<&mut [f32]>> = match want_x {
            true => dx.chunks_mut(image).map(Some).collect(),
            false => (0..b).map(|_| None).collect(),
        };
        // Each task sums the kernel's gradient over its items in its own matrix.
        let dk = items
            .into_par_iter()
            .enumerate()
            .fold(
                || (vec![0f32; if want_kernel { c_out * ckk } else { 0 }], Vec::new()),
                |(mut dk, mut band_buf), (i, dx_item)| {
                    let item = Item {
                        x: &x[i * image..][..image],
                        grad: &grad[i * c_out * plane..][..c_out * plane],
                        dx: dx_item,
                    };
                    self.item_backward(kernel, item, &mut dk, &mut band_buf);
                    (dk, band_buf)
                },
            )
            .map(|(dk, _)| dk)
            .reduce(Vec::new, |mut sum, part| {
                if sum.is_empty() {
                    return part;
                }
                sum.iter_mut().zip(&part).for_each(|(s, v)| *s += v);
                sum
            });
        Ok(Grads { x: want_x.then_some(dx), kernel: want_kernel.then_some(dk), bias })
    }

    /// One item's gradients, band by band: the kernel's added into `dk`
    /// (empty where it is not wanted), the input's written into `item.dx`.
    /// `band_buf` holds a band's patches or their gradient.
    fn item_backward(&self, kernel: &[f32], item: Item, dk: &mut [f32], band_buf: &mut Vec<f32>) {
        let sgemm = blas::sgemm().expect("only built where BLAS is open");
        let (g, c_out) = (self.g, self.c_out);
        let (oh, ow) = g.output().expect("checked when the op was built");
        let (plane, kk, ckk) = (oh * ow, g.k * g.k, g.c * g.k * g.k);
        let Item { x, grad, mut dx } = item;
        let n = |v: usize| v as i32;
        for y0 in (0..oh).step_by(self.per_band) {
            let band = y0..(y0 + self.per_band).min(oh);
            let pixels = band.len() * ow;
            // This band's columns of the item's gradient, `plane` apart.
            let band_grad = grad[y0 * ow..].as_ptr();
            if !dk.is_empty() {
                g.gather_band(x, band.clone(), band_buf);
                // dW += dY_band · P_bandᵀ.
                // SAFETY: `band_grad` is `c_out` rows of `pixels` values
                // `plane` apart; the patches are `ckk` rows of `pixels`;
                // `dk` is `c_out × ckk`.
                unsafe {
                    sgemm(
                        blas::ROW_MAJOR,
                        blas::NO_TRANS,
                        blas::TRANS,
                        n(c_out),
                        n(ckk),
                        n(pixels),
                        1.0,
                        band_grad,
                        n(plane),
                        band_buf.as_ptr(),
                        n(pixels),
                        1.0,
                        dk.as_mut_ptr(),
                        n(ckk),
                    );
                }
            }
            if let Some(dx) = dx.as_deref_mut() {
                // dP_band = Wᵀ · dY_band, written whole by sgemm (`beta = 0`).
                band_buf.resize(ckk * pixels, 0.0);
                // SAFETY: as above; the patch gradient is `ckk` rows of `pixels`.
                unsafe {
                    sgemm(
                        blas::ROW_MAJOR,
                        blas::TRANS,
                        blas::NO_TRANS,
                        n(ckk),
                        n(pixels),
                        n(c_out),
                        1.0,
                        kernel.as_ptr(),
                        n(ckk),
                        band_grad,
                        n(plane),
                        0.0,
                        band_buf.as_mut_ptr(),
                        n(pixels),
                    );
                }
                let channels = band_buf[..ckk * pixels].chunks_exact(kk * pixels);
                for (src, dst) in channels.zip(dx.chunks_exact_mut(g.h * g.w)) {
                    g.scatter(src, band.clone(), dst);
                }
            }
        }
    }

    /// [`Self::backward`] on tensors: the gradients of `x`, `kernel` and
    /// `bias` (where there is one) that a gradient reaches.
    fn grads(
        &self,
        x: &Tensor,
        kernel: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let grad = grad.contiguous()?;
        let grads = {
            let (xs, xl) = x.storage_and_layout();
            let (ks, kl) = kernel.storage_and_layout();
            let (ys, yl) = y.storage_and_layout();
            let (gs, gl) = grad.storage_and_layout();
            let (Storage::Cpu(xs), Storage::Cpu(ks), Storage::Cpu(ys), Storage::Cpu(gs)) = (&*xs, &*ks, &*ys, &*gs)
            else {
                candle_core::bail!("conv2d backward: an operand is not on the CPU");
            };
            let want = [x.track_op(), kernel.track_op(), bias.is_some_and(|b| b.track_op())];
            let op = "conv2d backward";
            self.backward(values(xs, xl, op)?, values(ks, kl, op)?, values(ys, yl, op)?, values(gs, gl, op)?, want)?
        };
        let tensor = |v: Option<Vec<f32>>, like: &Tensor| v.map(|v| Tensor::from_vec(v, like.dims(), like.device()));
        Ok([
            tensor(grads.x, x).transpose()?,
            tensor(grads.kernel, kernel).transpose()?,
            bias.and_then(|b| tensor(grads.bias, b)).transpose()?,
        ])
    }
}

impl CustomOp2 for TrainedConv {
    fn name(&self) -> &'static str {
        "conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.forward(values(s1, l1, "conv2d")?, values(s2, l2, "conv2d")?, None)
    }

    fn bwd(&self, x: &Tensor, kernel: &Tensor, y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [dx, dk, _] = self.grads(x, kernel, None, y, grad)?;
        Ok((dx, dk))
    }
}

impl CustomOp3 for TrainedConv {
    fn name(&self) -> &'static str {
        "conv2d"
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
        let op = "conv2d";
        self.forward(values(s1, l1, op)?, values(s2, l2, op)?, Some(values(s3, l3, op)?))
    }

    fn bwd(
        &self,
        x: &Tensor,
        kernel: &Tensor,
        bias: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dk, db] = self.grads(x, kernel, Some(bias), y, grad)?;
        Ok((dx, dk, db))
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::CASES;
    use super::*;
    use crate::kernels::blas::Bias;
    use crate::testing::max_diff;
    use candle_core::{Device, Var};

    /// The fused op against im2col, the product and col2im as separate ops
    /// (each tested against candle in `conv`): outputs and every gradient,
    /// with and without bias and ReLU, with an input no gradient reaches,
    /// in one band per image and in bands of one and two rows.
    #[test]
    fn matches_the_composed_convolution() {
        if blas::sgemm().is_none() {
            eprintln!("SKIPPED: no BLAS is open, so training convolves through the composed ops");
            return;
        }
        let dev = Device::Cpu;
        let var = |s: &[usize]| Var::from_tensor(&Tensor::randn(0f32, 1f32, s, &dev).unwrap()).unwrap();
        for (h, w, k, p, s) in CASES {
            let variants =
                [(true, true, true, 0), (false, false, true, 1), (true, false, false, 2), (true, true, true, 2)];
            for (with_bias, relu, input_tracked, per_band) in variants {
                let case =
                    format!("{h}×{w} k{k} p{p} s{s} bias {with_bias} relu {relu} dx {input_tracked} band {per_band}");
                let x = var(&[3, 2, h, w]);
                let kernel = var(&[5, 2 * k * k]);
                let bias = var(&[5]);
                let input = match input_tracked {
                    true => x.as_tensor().clone(),
                    false => x.as_tensor().detach(),
                };
                let g = Patches { c: 2, h, w, k, stride: s, padding: p };
                let (oh, ow) = g.output().unwrap();
                let dims = (3, 5, oh, ow);
                let bias_in = with_bias.then_some(bias.as_tensor());
                let ours = match per_band {
                    0 => conv2d(&input, kernel.as_tensor(), bias_in, relu, g).unwrap(),
                    _ => {
                        TrainedConv { g, c_out: 5, relu, per_band }.apply(&input, kernel.as_tensor(), bias_in).unwrap()
                    }
                };
                let patches = input.apply_op1(g).unwrap();
                let theirs = match with_bias {
                    true => {
                        blas::with_bias(kernel.as_tensor(), &patches, bias.as_tensor(), Bias::PerRow, relu).unwrap()
                    }
                    false => blas::matmul(kernel.as_tensor(), &patches).unwrap(),
                }
                .reshape(dims)
                .unwrap();
                assert_eq!(ours.dims(), theirs.dims(), "{case}");
                assert!(max_diff(&ours, &theirs) < 1e-4, "{case}");
                let weight = Tensor::randn(0f32, 1f32, ours.dims(), &dev).unwrap();
                let loss = |y: &Tensor| (y * &weight).unwrap().sum_all().unwrap().backward().unwrap();
                let (g1, g2) = (loss(&ours), loss(&theirs));
                for (name, v, expected) in
                    [("x", &x, input_tracked), ("kernel", &kernel, true), ("bias", &bias, with_bias)]
                {
                    let (a, b) = (g1.get(v.as_tensor()), g2.get(v.as_tensor()));
                    assert_eq!(a.is_some(), expected, "{case}: gradient of {name}");
                    if let (Some(a), Some(b)) = (a, b) {
                        assert_eq!(a.dims(), v.dims(), "{case}: {name}");
                        assert!(max_diff(a, b) < 1e-3, "{case}: gradient of {name}, {}", max_diff(a, b));
                    }
                }
            }
        }
    }
}
