//! Products with a bias (and a ReLU) applied to each output tile while it is
//! still in cache: linear layers and convolutions.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{matmul, matrix_view, on_blas, product_grads, Operands, OutPtr, Product};

/// `x · wᵀ + bias` for `x` of shape `[…, rows, in]` and `w` of shape
/// `[out, in]`: one product over all leading dimensions, the bias added to
/// each tile of the output while it is still in cache.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    affine(x, w, bias, false)
}

/// `relu(x · wᵀ + bias)`, the bias and the ReLU applied in the same pass.
pub fn linear_relu(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    affine(x, w, bias, true)
}

fn affine(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, relu: bool) -> Result<Tensor> {
    let r = x.rank();
    match bias {
        // All rows in one product ([`with_bias`] falls back on its own).
        Some(bias) if r >= 2 && w.rank() == 2 && x.dim(r - 1)? > 0 => {
            let k = x.dim(r - 1)?;
            let mut out = x.dims().to_vec();
            out[r - 1] = w.dim(0)?;
            let rows = x.contiguous()?.reshape((x.elem_count() / k, k))?;
            with_bias(&rows, &w.t()?, bias, Bias::PerColumn, relu)?.reshape(out)
        }
        _ => {
            let y = matmul(x, &w.t()?)?;
            let y = match bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            };
            if relu {
                y.relu()
            } else {
                Ok(y)
            }
        }
    }
}

/// Where a bias vector goes in a product's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bias {
    /// `bias[j]` on column `j` (a linear layer's output features).
    PerColumn,
    /// `bias[i]` on row `i` (a convolution's output channels).
    PerRow,
}

/// `a · b + bias` (then ReLU when `relu`), the bias and the ReLU applied to
/// each tile of the output while it is still in cache. `a` `[…, m, k]` or
/// `[m, k]`, `b` `[…, k, n]` or `[k, n]`, as for [`matmul`] with equal or
/// absent batch dimensions.
pub fn with_bias(a: &Tensor, b: &Tensor, bias: &Tensor, along: Bias, relu: bool) -> Result<Tensor> {
    let (ra, rb) = (a.rank(), b.rank());
    let same_batch = ra == 2 || rb == 2 || a.dims()[..ra - 2] == b.dims()[..rb - 2];
    if !on_blas(&[a, b, bias]) || ra < 2 || rb < 2 || !same_batch || bias.rank() != 1 {
        let y = matmul(a, b)?;
        let y = match along {
            Bias::PerColumn => y.broadcast_add(bias)?,
            Bias::PerRow => y.broadcast_add(&bias.reshape(((), 1))?)?,
        };
        return if relu { y.relu() } else { Ok(y) };
    }
    let (m, k, n) = (a.dim(ra - 2)?, a.dim(ra - 1)?, b.dim(rb - 1)?);
    let want = if along == Bias::PerRow { m } else { n };
    if b.dim(rb - 2)? != k || bias.dim(0)? != want {
        candle_core::bail!("matmul: {:?} · {:?} + bias {:?} do not fit", a.dims(), b.dims(), bias.dims());
    }
    matrix_view(a.clone())?.apply_op3(&matrix_view(b.clone())?, &bias.contiguous()?, Affine { along, relu })
}

struct Affine {
    along: Bias,
    relu: bool,
}

impl CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        "openblas-sgemm-bias"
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
        let x = Operands::new(s1, l1, s2, l2)?;
        let Product { m, n, .. } = x.product;
        let bias = &s3.as_slice::<f32>()?[l3.start_offset()..];
        // Not zeroed first: each tile's bias is written, then the product added.
        let len = x.batches * m * n;
        let mut out = Vec::<f32>::with_capacity(len);
        let c = OutPtr(out.as_mut_ptr());
        x.product.tiles(x.batches, rayon::current_num_threads()).par_iter().for_each(|tile| {
            let c = &c;
            let (rows, cols) = match tile.split_rows {
                true => (tile.range.clone(), 0..n),
                false => (0..m, tile.range.clone()),
            };
            // SAFETY: tiles cover disjoint parts of `out`; each touches only its own.
            let entry = unsafe { c.0.add(tile.batch * m * n) };
            for r in rows.clone() {
                // SAFETY: within the tile; raw writes, as the entries are not yet initialised.
                let start = unsafe { entry.add(r * n + cols.start) };
                match self.along {
                    Bias::PerColumn => unsafe {
                        std::ptr::copy_nonoverlapping(bias[cols.clone()].as_ptr(), start, cols.len())
                    },
                    Bias::PerRow => (0..cols.len()).for_each(|j| unsafe { start.add(j).write(bias[r]) }),
                }
            }
            let row = |r: usize| unsafe { std::slice::from_raw_parts_mut(entry.add(r * n + cols.start), cols.len()) };
            // SAFETY: as above; `beta = 1` adds the product to the bias.
            unsafe { x.run(tile, tile.batch, entry, 1.0) }
            if self.relu {
                rows.for_each(|r| row(r).iter_mut().for_each(|y| *y = y.max(0.0)));
            }
        });
        // SAFETY: the tiles cover the output, and each wrote all of its part.
        unsafe { out.set_len(len) };
        let mut shape = x.batch_dims;
        shape.extend([m, n]);
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = match self.relu {
            true => crate::kernels::where_positive(&grad.contiguous()?, res)?,
            false => grad.contiguous()?,
        };
        let (grad_a, grad_b) = product_grads(a, b, &grad)?;
        let grad_bias = grad.apply_op1_no_bwd(&BiasGrad(self.along))?;
        Ok((grad_a, grad_b, Some(grad_bias)))
    }
}

/// The bias's gradient: the output gradient `[…, m, n]` summed over all but
/// the bias's dimension (n per column, m per row), in one pass. candle's
/// sums over the rows were a strided reduction per dimension.
struct BiasGrad(Bias);

impl candle_core::CustomOp1 for BiasGrad {
    fn name(&self) -> &'static str {
        "bias-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = l.dims();
        let (&n, &m) = (dims.last().unwrap_or(&1), dims.len().checked_sub(2).map_or(&1, |i| &dims[i]));
        let g = crate::kernels::values(s, l, "bias-grad")?;
        let len = if self.0 == Bias::PerRow { m } else { n };
        // Per task, a run of whole `n`-long rows; partial sums, then their sum.
        let rows_per_task = (1 << 14) / n.max(1) + 1;
        let sum = g
            .par_chunks(rows_per_task * n.max(1))
            .enumerate()
            .map(|(t, chunk)| {
                let mut acc = vec![0f32; len];
                for (r, row) in chunk.chunks_exact(n.max(1)).enumerate() {
                    match self.0 {
                        Bias::PerColumn => acc.iter_mut().zip(row).for_each(|(a, v)| *a += v),
                        Bias::PerRow => acc[(t * rows_per_task + r) % m] += row.iter().sum::<f32>(),
                    }
                }
                acc
            })
            .reduce(
                || vec![0f32; len],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                    a
                },
            );
        Ok((CpuStorage::F32(sum), Shape::from(len)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;
    use candle_core::{DType, Device, Var};

    #[test]
    fn gradients_match_candles() {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::randn(0f32, 1f32, (3, 5, 7), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1f32, (4, 7), &dev).unwrap()).unwrap();
        let bias = Var::from_tensor(&Tensor::randn(0f32, 1f32, 4, &dev).unwrap()).unwrap();
        for relu in [false, true] {
            let ours = match relu {
                false => linear(a.as_tensor(), w.as_tensor(), Some(bias.as_tensor())).unwrap(),
                true => linear_relu(a.as_tensor(), w.as_tensor(), Some(bias.as_tensor())).unwrap(),
            };
            let mut theirs = a
                .as_tensor()
                .broadcast_matmul(&w.as_tensor().t().unwrap())
                .unwrap()
                .broadcast_add(bias.as_tensor())
                .unwrap();
            if relu {
                theirs = theirs.relu().unwrap();
            }
            assert_eq!(ours.dims(), &[3, 5, 4]);
            assert!(max_diff(&ours, &theirs) < 1e-4, "relu {relu}");
            let weight = Tensor::randn(0f32, 1f32, ours.dims(), &dev).unwrap();
            let g1 = (&ours * &weight).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (&theirs * &weight).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&a, &w, &bias] {
                let (x, y) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
                assert_eq!(x.dims(), v.dims());
                assert!(max_diff(x, y) < 1e-3, "relu {relu}");
            }
        }
        // A convolution's bias, one per output row of a batched product,
        // and patches that no gradient reaches (an image's): none is made for them.
        let w = Var::from_tensor(&Tensor::randn(0f32, 1f32, (4, 5), &dev).unwrap()).unwrap();
        let patches = Tensor::randn(0f32, 1f32, (3, 5, 6), &dev).unwrap();
        let ours = with_bias(w.as_tensor(), &patches, bias.as_tensor(), Bias::PerRow, false).unwrap();
        let row_bias = bias.as_tensor().reshape((4, 1)).unwrap();
        let theirs = w.as_tensor().broadcast_matmul(&patches).unwrap().broadcast_add(&row_bias).unwrap();
        assert!(max_diff(&ours, &theirs) < 1e-4);
        let weight = Tensor::randn(0f32, 1f32, ours.dims(), &dev).unwrap();
        let g1 = (&ours * &weight).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &weight).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g1.get(&patches).is_none(), "a gradient for the patches");
        for v in [&w, &bias] {
            assert!(max_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-3);
        }
        // A transposed input and a weight that is a block of a larger one.
        let x = Tensor::randn(0f32, 1f32, (7, 5), &dev).unwrap().t().unwrap();
        let big = Tensor::randn(0f32, 1f32, (9, 7), &dev).unwrap();
        let (w, b) = (big.narrow(0, 2, 4).unwrap(), Tensor::randn(0f32, 1f32, 4, &dev).unwrap());
        let want = x.matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        assert!(max_diff(&linear(&x, &w, Some(&b)).unwrap(), &want) < 1e-4);
        assert!(linear(&x, &w, Some(&Tensor::zeros(3, DType::F32, &dev).unwrap())).is_err());
    }
}
