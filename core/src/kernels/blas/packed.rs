//! `x · wᵀ + bias` with `w` packed once, for inference on x86-64 CPUs with
//! AVX2 and FMA.
//!
//! OpenBLAS packs the weight again in every call before it multiplies. At
//! the policy's 100 query rows that packing is a tenth of a denoising step,
//! and it is the same work each time, since the weights do not change. Here
//! the weight is laid out once as 16-column panels (`[out/16][in][16]`),
//! the rows of `x` as 6-row blocks per call, and a 6 × 16 register tile
//! accumulates over runs of [`K_RUN`] of the inner dimension. On the 2-core
//! reference machine this reaches 160–175 GFLOPS at 100 rows, against
//! OpenBLAS's 137–152 on the same products.

use std::sync::Arc;

use candle_core::{DType, Result, Storage, Tensor};
use rayon::prelude::*;

use super::bf16::{self, Precision};
use super::OutPtr;

/// Output columns per panel (two 8-lane registers).
const PANEL: usize = 16;
/// Rows of `x` per register tile.
const ROWS: usize = 6;
/// Inner-dimension run per tile: a panel's run (32 KiB) stays in L1 while
/// all row blocks pass over it.
const K_RUN: usize = 512;

/// A `[out, in]` weight as 16-column f32 panels, or as the bfloat16
/// panels of [`bf16`].
#[derive(Debug, Clone)]
pub struct PackedWeight {
    panels: Panels,
    out: usize,
    inner: usize,
}

#[derive(Debug, Clone)]
enum Panels {
    F32(Arc<Vec<f32>>),
    Bf16(Arc<Vec<u16>>),
}

/// What is added to each output row.
#[derive(Debug, Clone, Copy)]
pub enum RowBias<'a> {
    /// `[out]`, the same for every row.
    Vector(&'a Tensor),
    /// `[L, out]`: row `r` of the output gets row `r mod L` (per-position
    /// constants, the same for every batch item).
    PerPosition(&'a Tensor),
}

impl PackedWeight {
    /// `w` `[out, in]` packed, or `None` where this kernel cannot run (no
    /// AVX2/FMA, not an f32 CPU tensor): callers keep the BLAS path then.
    pub fn new(w: &Tensor) -> Result<Option<Self>> {
        Self::with_precision(w, Precision::F32)
    }

    /// `w` packed for products in `precision` where this CPU computes in it,
    /// else in f32 ([`Precision::effective`]); `None` as for [`Self::new`].
    pub fn with_precision(w: &Tensor, precision: Precision) -> Result<Option<Self>> {
        if !avx2_fma() || !w.device().is_cpu() || w.dtype() != DType::F32 || w.rank() != 2 {
            return Ok(None);
        }
        let (out, inner) = w.dims2()?;
        let w = w.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        if precision.effective() == Precision::Bf16 {
            let panels = Panels::Bf16(Arc::new(bf16::pack_weight(&w, out, inner)));
            return Ok(Some(Self { panels, out, inner }));
        }
        let mut panels = vec![0f32; out.div_ceil(PANEL) * inner * PANEL];
        for (p, panel) in panels.chunks_exact_mut(inner * PANEL).enumerate() {
            for j in 0..PANEL.min(out - p * PANEL) {
                let row = &w[(p * PANEL + j) * inner..][..inner];
                for (k, &x) in row.iter().enumerate() {
                    panel[k * PANEL + j] = x;
                }
            }
        }
        Ok(Some(Self { panels: Panels::F32(Arc::new(panels)), out, inner }))
    }

    /// The precision its products run in.
    pub fn precision(&self) -> Precision {
        match self.panels {
            Panels::F32(_) => Precision::F32,
            Panels::Bf16(_) => Precision::Bf16,
        }
    }

    /// `x` `[…, in]` → `[…, out]`, `relu` applied when asked.
    pub fn forward(&self, x: &Tensor, bias: RowBias, relu: bool) -> Result<Tensor> {
        let (n, k) = (self.out, self.inner);
        let r = x.rank();
        if r == 0 || x.dim(r - 1)? != k || x.dtype() != DType::F32 {
            candle_core::bail!(
                "packed linear: input {:?} ({:?}) does not fit a [{n}, {k}] weight",
                x.dims(),
                x.dtype()
            );
        }
        let m = x.elem_count() / k.max(1);
        let (bias, period) = match bias {
            RowBias::Vector(b) if b.dims() == [n] => (b.contiguous()?, 1),
            RowBias::PerPosition(b)
                if b.rank() == 2 && b.dim(1)? == n && b.dim(0)? > 0 && m.is_multiple_of(b.dim(0)?) =>
            {
                (b.contiguous()?, b.dim(0)?)
            }
            RowBias::Vector(b) | RowBias::PerPosition(b) => {
                candle_core::bail!("packed linear: bias {:?} does not fit {m} rows of {n}", b.dims())
            }
        };
        let x = x.contiguous()?;
        let (x_storage, x_layout) = x.storage_and_layout();
        let (b_storage, b_layout) = bias.storage_and_layout();
        let x_rows = cpu_slice(&x_storage, x_layout.start_offset(), m * k)?;
        let bias = cpu_slice(&b_storage, b_layout.start_offset(), period * n)?;
        // The bias is where the products accumulate into.
        let mut out = Vec::with_capacity(m * n);
        (0..m).for_each(|row| out.extend_from_slice(&bias[(row % period) * n..][..n]));
        let mut shape = x.dims().to_vec();
        shape[r - 1] = n;
        let weights = match &self.panels {
            Panels::F32(panels) => panels,
            Panels::Bf16(panels) => {
                bf16::accumulate(panels, x_rows, m, k, n, &mut out, relu)?;
                return Tensor::from_vec(out, shape, x.device());
            }
        };
        let blocks = pack_rows(x_rows, m, k);
        for_each_panel(&mut out, m, n, PANEL, relu, |p, cols, c| {
            let panel = &weights[p * k * PANEL..][..k * PANEL];
            // SAFETY: `c` is this panel's first column of `out`'s `m` rows,
            // `n` apart, which only this task writes.
            unsafe { panel_product(&blocks, panel, m, k, c, n, cols) };
        });
        Tensor::from_vec(out, shape, x.device())
    }
}

/// `product(p, cols, c)` for each `width`-column panel `p` of the `m` × `n`
/// row-major `out` (`c` points at the panel's first column, `cols` ≤ `width`
/// of them), the panels split evenly over the rayon threads; then ReLU over
/// the panel's columns when `relu`. The products of both packed kernels.
pub(super) fn for_each_panel(
    out: &mut [f32],
    m: usize,
    n: usize,
    width: usize,
    relu: bool,
    product: impl Fn(usize, usize, *mut f32) + Sync,
) {
    assert_eq!(out.len(), m * n, "packed product: output buffer");
    let c = OutPtr(out.as_mut_ptr());
    let panels = n.div_ceil(width);
    let threads = rayon::current_num_threads().min(panels).max(1);
    (0..threads).into_par_iter().for_each(|t| {
        let c = &c;
        for p in panels * t / threads..panels * (t + 1) / threads {
            let cols = width.min(n - p * width);
            // SAFETY: panel `p`'s columns lie inside every row of `out`.
            product(p, cols, unsafe { c.0.add(p * width) });
            if relu {
                for row in 0..m {
                    // SAFETY: this task alone writes columns `p·width ..` of every row.
                    let y = unsafe { std::slice::from_raw_parts_mut(c.0.add(row * n + p * width), cols) };
                    y.iter_mut().for_each(|v| *v = v.max(0.0));
                }
            }
        }
    });
}

fn cpu_slice(storage: &Storage, start: usize, len: usize) -> Result<&[f32]> {
    match storage {
        Storage::Cpu(s) => Ok(&s.as_slice::<f32>()?[start..][..len]),
        _ => candle_core::bail!("packed linear: an operand is not on the CPU"),
    }
}

/// `c[i][j] += Σₖ x[i][k] · w[j][k]` for one panel (`cols` ≤ 16 columns
/// of `c`, rows `ld` apart) and all `m` rows of `blocks`.
///
/// # Safety
/// `c` must hold `m` rows of `cols` values `ld` apart, written by no one else.
unsafe fn panel_product(blocks: &[f32], panel: &[f32], m: usize, k: usize, c: *mut f32, ld: usize, cols: usize) {
    for k0 in (0..k).step_by(K_RUN) {
        let run = K_RUN.min(k - k0);
        for (b, block) in blocks.chunks_exact(k * ROWS).enumerate() {
            let rows = ROWS.min(m - b * ROWS);
            let tile = c.add(b * ROWS * ld);
            tile_product(&block[k0 * ROWS..][..run * ROWS], &panel[k0 * PANEL..][..run * PANEL], tile, ld, rows, cols);
        }
    }
}

/// Rows of `x` `[m, k]` as 6-row blocks `[m/6][k][6]`, the last one padded with zeros.
fn pack_rows(x: &[f32], m: usize, k: usize) -> Vec<f32> {
    let mut blocks = vec![0f32; m.div_ceil(ROWS) * k * ROWS];
    blocks.par_chunks_mut(k * ROWS).enumerate().for_each(|(b, block)| {
        for i in 0..ROWS.min(m - b * ROWS) {
            let row = &x[(b * ROWS + i) * k..][..k];
            for (kk, &v) in row.iter().enumerate() {
                block[kk * ROWS + i] = v;
            }
        }
    });
    blocks
}

/// Whether this CPU has the AVX2 and FMA the tile kernel is written in
/// (always false off x86-64).
fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `tile[i][j] += Σₖ rows[k][i] · panel[k][j]` for the first `rows` × `cols`
/// of a 6 × 16 tile whose rows are `ld` apart.
fn tile_product(rows_k: &[f32], panel_k: &[f32], tile: *mut f32, ld: usize, rows: usize, cols: usize) {
    debug_assert_eq!(rows_k.len() / ROWS, panel_k.len() / PANEL);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `PackedWeight::new` only packs where the CPU has AVX2 and FMA;
    // the slices hold `run` steps of 6 and 16 values.
    unsafe {
        avx2::tile_product(rows_k, panel_k, tile, ld, rows, cols)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("PackedWeight::new packs nothing off x86-64: {:p} {ld} {rows} {cols}", tile)
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{PANEL, ROWS};

    /// One inner-dimension step: 6 broadcasts against two 8-lane loads.
    macro_rules! step {
        ($acc:ident, $a:ident, $b:ident) => {
            let b0 = _mm256_loadu_ps($b);
            let b1 = _mm256_loadu_ps($b.add(8));
            for i in 0..ROWS {
                let x = _mm256_broadcast_ss(&*$a.add(i));
                $acc[2 * i] = _mm256_fmadd_ps(x, b0, $acc[2 * i]);
                $acc[2 * i + 1] = _mm256_fmadd_ps(x, b1, $acc[2 * i + 1]);
            }
            $a = $a.add(ROWS);
            $b = $b.add(PANEL);
        };
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile_product(
        rows_k: &[f32],
        panel_k: &[f32],
        tile: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        let steps = rows_k.len() / ROWS;
        let mut acc = [_mm256_setzero_ps(); 2 * ROWS];
        let (mut a, mut b) = (rows_k.as_ptr(), panel_k.as_ptr());
        for _ in 0..steps / 4 {
            step!(acc, a, b);
            step!(acc, a, b);
            step!(acc, a, b);
            step!(acc, a, b);
        }
        for _ in 0..steps % 4 {
            step!(acc, a, b);
        }
        if cols == PANEL {
            for i in 0..rows {
                let c = tile.add(i * ld);
                _mm256_storeu_ps(c, _mm256_add_ps(_mm256_loadu_ps(c), acc[2 * i]));
                _mm256_storeu_ps(c.add(8), _mm256_add_ps(_mm256_loadu_ps(c.add(8)), acc[2 * i + 1]));
            }
        } else {
            let mut sums = [0f32; PANEL];
            for i in 0..rows {
                _mm256_storeu_ps(sums.as_mut_ptr(), acc[2 * i]);
                _mm256_storeu_ps(sums.as_mut_ptr().add(8), acc[2 * i + 1]);
                for (j, s) in sums.iter().take(cols).enumerate() {
                    *tile.add(i * ld + j) += s;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;
    use candle_core::Device;

    #[test]
    fn equals_the_plain_product() {
        let dev = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1f32, s, &dev).unwrap();
        let Some(_) = PackedWeight::new(&r(&[16, 4])).unwrap() else {
            return; // no AVX2/FMA: the BLAS path runs instead.
        };
        // Partial panels and row blocks, several inner-dimension runs, a batch.
        for (batch, m, k, n) in [(1, 100, 512, 48), (2, 7, 1030, 20), (1, 1, 5, 16), (3, 13, 64, 33)] {
            let (x, w) = (r(&[batch, m, k]), r(&[n, k]));
            let packed = PackedWeight::new(&w).unwrap().unwrap();
            let plain = x.broadcast_matmul(&w.t().unwrap()).unwrap();
            let tol = 1e-5 * k as f32;
            let b = r(&[n]);
            let got = packed.forward(&x, RowBias::Vector(&b), false).unwrap();
            assert_eq!(got.dims(), &[batch, m, n]);
            assert!(max_diff(&got, &plain.broadcast_add(&b).unwrap()) < tol, "{m}x{k}x{n}");
            // A bias per position, repeating for each batch item; ReLU.
            let per_position = r(&[m, n]);
            let got = packed.forward(&x, RowBias::PerPosition(&per_position), true).unwrap();
            let want = plain.broadcast_add(&per_position).unwrap().relu().unwrap();
            assert!(max_diff(&got, &want) < tol, "{m}x{k}x{n}, per position");
        }
        let packed = PackedWeight::new(&r(&[8, 4])).unwrap().unwrap();
        let e = packed.forward(&r(&[2, 5]), RowBias::Vector(&r(&[8])), false).unwrap_err().to_string();
        assert!(e.contains("[2, 5]") && e.contains("[8, 4]"), "{e}");
        assert!(packed.forward(&r(&[2, 4]), RowBias::Vector(&r(&[7])), false).is_err());
        assert!(packed.forward(&r(&[3, 4]), RowBias::PerPosition(&r(&[2, 8])), false).is_err());
    }

    #[test]
    fn bf16_panels_where_the_cpu_has_them_else_f32() {
        let dev = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1f32, s, &dev).unwrap();
        let (x, w, b) = (r(&[2, 30, 300]), r(&[40, 300]), r(&[40]));
        let Some(packed) = PackedWeight::with_precision(&w, Precision::Bf16).unwrap() else {
            return; // no AVX2/FMA: the BLAS path runs instead.
        };
        assert_eq!(packed.precision(), Precision::Bf16.effective());
        let got = packed.forward(&x, RowBias::Vector(&b), true).unwrap();
        let want = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap().relu().unwrap();
        let d = max_diff(&got, &want);
        match packed.precision() {
            // Operands rounded to 8 significant bits: off, but not by much.
            Precision::Bf16 => assert!(d > 0.0 && d < 0.5, "{d}"),
            Precision::F32 => assert!(d < 1e-5 * 300.0, "{d}"),
        }
    }
}
