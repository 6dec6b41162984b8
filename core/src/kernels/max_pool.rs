//! ResNet's 3×3 max-pool with stride 2 and padding 1, as one pass forward
//! and one backward. A window's cells outside the map are skipped
//! (PyTorch's padding), with no padded copy; the gradient goes to each
//! window's first maximum, as PyTorch's does. candle has no gradient for
//! overlapping pooling: the maximum of nine strided views of a padded copy
//! (what runs off the CPU) made about a hundred passes over the stem's
//! activations per training step, forward and backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::values;

/// `x` `[B, C, H, W]` → `[B, C, ⌈H/2⌉, ⌈W/2⌉]`.
pub fn max_pool_3x3_stride_2(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        return x.contiguous()?.apply_op1(MaxPool);
    }
    strided_views(x)
}

/// The same pool from candle's ops, with their gradients; zero padding is
/// exact after a ReLU.
fn strided_views(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    // One more zero row and column so every view has 2·oh rows to pair up.
    let padded = x.pad_with_zeros(2, 1, 2)?.pad_with_zeros(3, 1, 2)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        for dx in 0..3 {
            let view = padded
                .narrow(2, dy, 2 * oh)?
                .narrow(3, dx, 2 * ow)?
                .reshape((b, c, oh, 2, ow, 2))?
                .narrow(3, 0, 1)?
                .narrow(5, 0, 1)?
                .reshape((b, c, oh, ow))?;
            out = Some(match out {
                Some(m) => m.maximum(&view)?,
                None => view,
            });
        }
    }
    Ok(out.expect("nine views"))
}

/// A map's size and its pooled size.
fn sizes(l: &Layout) -> Result<(usize, usize, usize, usize, usize)> {
    let (b, c, h, w) = l.shape().dims4()?;
    if h == 0 || w == 0 {
        candle_core::bail!("max-pool: an empty {h}×{w} map");
    }
    Ok((b * c, h, w, (h - 1) / 2 + 1, (w - 1) / 2 + 1))
}

/// The index in `map` (`h × w`) of the first maximum of output cell `(oy, ox)`'s window, and the maximum.
#[inline(always)]
fn window_max(map: &[f32], (h, w): (usize, usize), (oy, ox): (usize, usize)) -> (usize, f32) {
    let rows = (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h);
    let cols = (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w);
    let (mut at, mut m) = (rows.start * w + cols.start, f32::NEG_INFINITY);
    for y in rows {
        for x in cols.clone() {
            if map[y * w + x] > m {
                (at, m) = (y * w + x, map[y * w + x]);
            }
        }
    }
    (at, m)
}

struct MaxPool;

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool-3x3-stride-2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (maps, h, w, oh, ow) = sizes(l)?;
        let x = values(s, l, "max-pool")?;
        let mut out = vec![0f32; maps * oh * ow];
        out.par_chunks_mut(oh * ow).zip(x.par_chunks(h * w)).for_each(|(out, map)| {
            for oy in 0..oh {
                for ox in 0..ow {
                    out[oy * ow + ox] = window_max(map, (h, w), (oy, ox)).1;
                }
            }
        });
        let (b, c, ..) = l.shape().dims4()?;
        Ok((CpuStorage::F32(out), Shape::from((b, c, oh, ow))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&grad.contiguous()?, &MaxPoolGrad)?))
    }
}

/// Each output cell's gradient added at its window's first maximum.
struct MaxPoolGrad;

impl CustomOp2 for MaxPoolGrad {
    fn name(&self) -> &'static str {
        "max-pool-3x3-stride-2-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (maps, h, w, oh, ow) = sizes(l1)?;
        let (x, g) = (values(s1, l1, "max-pool")?, values(s2, l2, "max-pool")?);
        if g.len() != maps * oh * ow {
            candle_core::bail!("max-pool: a gradient of {} values for {maps} maps of {oh}×{ow}", g.len());
        }
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(h * w).zip(x.par_chunks(h * w).zip(g.par_chunks(oh * ow))).for_each(|(dx, (map, g))| {
            for oy in 0..oh {
                for ox in 0..ow {
                    dx[window_max(map, (h, w), (oy, ox)).0] += g[oy * ow + ox];
                }
            }
        });
        Ok((CpuStorage::F32(dx), Shape::from(l1.dims())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_same, max_diff};
    use candle_core::{Device, Var};

    #[test]
    fn the_pool_matches_candles_and_its_gradient_the_strided_views() {
        let dev = Device::Cpu;
        for (h, w) in [(40, 60), (7, 10), (9, 9), (1, 3)] {
            // Distinct values (no ties), positive as after a ReLU.
            let x = Var::from_tensor(&Tensor::rand(0.1f32, 1f32, (2, 3, h, w), &dev).unwrap()).unwrap();
            let candles = x.as_tensor().pad_with_zeros(2, 1, 1).unwrap().pad_with_zeros(3, 1, 1).unwrap();
            let candles = candles.max_pool2d_with_stride(3, 2).unwrap();
            let ours = max_pool_3x3_stride_2(x.as_tensor()).unwrap();
            assert_eq!(ours.dims(), candles.dims());
            assert_eq!(max_diff(&ours, &candles), 0.0, "{h}×{w}");
            let probe = Tensor::randn(0f32, 1f32, ours.dims(), &dev).unwrap();
            let theirs = strided_views(x.as_tensor()).unwrap();
            assert_same(&ours, &theirs, &probe, &[&x], &format!("{h}×{w}"));
        }
    }
}
