//! `x · wᵀ + bias` with `w` packed once, for inference on x86-64 CPUs with
//! AVX2 and FMA (this file's tile) or AVX-512 ([`super::wide`]).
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

use super::aligned::Aligned;
use super::bf16::{self, Precision};
use super::dispatch::{self, Isa};
use super::{wide, OutPtr};

/// Output columns per panel (two 8-lane registers).
const PANEL: usize = 16;
/// Rows of `x` per register tile.
const ROWS: usize = 6;
/// Inner-dimension run per tile: a panel's run (32 KiB) stays in L1 while
/// all row blocks pass over it.
const K_RUN: usize = 512;

/// A `[out, in]` weight as 16-column f32 panels, the 32-column ones of
/// [`wide`], or the bfloat16 panels of [`bf16`].
#[derive(Debug, Clone)]
pub struct PackedWeight {
    panels: Panels,
    out: usize,
    inner: usize,
}

#[derive(Debug, Clone)]
enum Panels {
    F32(Arc<Aligned<f32>>),
    F32Wide(Arc<Aligned<f32>>),
    Bf16(Arc<Aligned<u16>>),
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
    /// `w` `[out, in]` packed for this CPU's f32 kernel, or `None` where
    /// BLAS computes its products ([`dispatch`]: no AVX2/FMA, or OpenBLAS
    /// on AVX-512 kernels) or `w` is not an f32 CPU matrix.
    pub fn new(w: &Tensor) -> Result<Option<Self>> {
        Self::with_precision(w, Precision::F32)
    }

    /// `w` packed for products in `precision` where this CPU computes in it,
    /// else as for [`Self::new`] ([`Precision::effective`]).
    pub fn with_precision(w: &Tensor, precision: Precision) -> Result<Option<Self>> {
        match precision.effective() {
            Precision::Bf16 => Self::with_kernel(w, Precision::Bf16, Isa::Avx512),
            Precision::F32 => Self::with_kernel(w, Precision::F32, dispatch::f32_kernel()),
        }
    }

    /// `w` packed for the widest kernel up to `isa` that this CPU has (any
    /// `FORESIGHT_PACKED` aside, for benchmarks and tests), in `precision`
    /// where that kernel computes in it (bf16: AVX-512 with AVX512-BF16),
    /// else in f32; `None` for [`Isa::Off`] or a `w` that is not an f32 CPU matrix.
    pub fn with_kernel(w: &Tensor, precision: Precision, isa: Isa) -> Result<Option<Self>> {
        let isa = isa.min(Isa::detected());
        if isa == Isa::Off || !w.device().is_cpu() || w.dtype() != DType::F32 || w.rank() != 2 {
            return Ok(None);
        }
        let (out, inner) = w.dims2()?;
        let w = w.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let panels = match isa {
            Isa::Avx512 if precision == Precision::Bf16 && bf16::cpu_has() => {
                Panels::Bf16(Arc::new(bf16::pack_weight(&w, out, inner)))
            }
            Isa::Avx512 => Panels::F32Wide(Arc::new(pack_panels(&w, out, inner, wide::PANEL))),
            _ => Panels::F32(Arc::new(pack_panels(&w, out, inner, PANEL))),
        };
        Ok(Some(Self { panels, out, inner }))
    }

    /// The precision its products run in.
    pub fn precision(&self) -> Precision {
        match self.panels {
            Panels::F32(_) | Panels::F32Wide(_) => Precision::F32,
            Panels::Bf16(_) => Precision::Bf16,
        }
    }

    /// Which kernel its products run on, for reports.
    pub fn kernel(&self) -> &'static str {
        match self.panels {
            Panels::F32(_) => dispatch::AVX2_F32,
            Panels::F32Wide(_) => dispatch::AVX512_F32,
            Panels::Bf16(_) => dispatch::AVX512_BF16,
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
            Panels::F32(panels) => panels.as_slice(),
            Panels::Bf16(panels) => {
                bf16::accumulate(panels.as_slice(), x_rows, m, k, n, &mut out, relu)?;
                return Tensor::from_vec(out, shape, x.device());
            }
            Panels::F32Wide(panels) => {
                wide::accumulate(panels.as_slice(), x_rows, m, k, n, &mut out, relu)?;
                return Tensor::from_vec(out, shape, x.device());
            }
        };
        let blocks = pack_rows(x_rows, m, k);
        let tiling = Tiling { width: PANEL, rows: ROWS, run: K_RUN };
        for_each_tile(&mut out, m, n, k, tiling, relu, |t| {
            tile_product(
                &blocks[t.block * k * ROWS + t.k0 * ROWS..][..t.run * ROWS],
                &weights[t.panel * k * PANEL + t.k0 * PANEL..][..t.run * PANEL],
                t.c,
                n,
                t.rows,
                t.cols,
            )
        });
        Tensor::from_vec(out, shape, x.device())
    }
}

/// How a packed kernel cuts its product: `width`-column panels of the
/// weight, `rows`-row blocks of `x`, `run` inner steps per register tile.
pub(super) struct Tiling {
    pub width: usize,
    pub rows: usize,
    pub run: usize,
}

/// One register tile's work: inner steps `k0 .. k0 + run` of weight panel
/// `panel` against row block `block`, added into the `rows` × `cols` of the
/// output at `c`.
pub(super) struct Tile {
    pub panel: usize,
    pub block: usize,
    pub k0: usize,
    pub run: usize,
    pub rows: usize,
    pub cols: usize,
    pub c: *mut f32,
}

/// `tile(…)` for every tile of the `m` × `n` row-major `out` over `steps`
/// inner steps, then ReLU when `relu`. The panels are split evenly over the
/// rayon threads, and each thread takes one inner run at a time across all
/// its panels and row blocks: that run of `x`'s blocks stays in L2 while
/// every panel passes over it, and a panel's run stays in L1 while every
/// block passes over it. (Each panel's whole inner dimension first, as
/// before, read `x` from L3 again for every panel once `x` outgrew L2: the
/// feed-forward's 484 × 3200 in `imagine`.) The products of all packed kernels.
pub(super) fn for_each_tile(
    out: &mut [f32],
    m: usize,
    n: usize,
    steps: usize,
    t: Tiling,
    relu: bool,
    tile: impl Fn(Tile) + Sync,
) {
    assert_eq!(out.len(), m * n, "packed product: output buffer");
    let c = OutPtr(out.as_mut_ptr());
    let panels = n.div_ceil(t.width);
    let threads = rayon::current_num_threads().min(panels).max(1);
    (0..threads).into_par_iter().for_each(|thread| {
        let c = &c;
        let mine = panels * thread / threads..panels * (thread + 1) / threads;
        for k0 in (0..steps).step_by(t.run) {
            let run = t.run.min(steps - k0);
            for panel in mine.clone() {
                let cols = t.width.min(n - panel * t.width);
                for block in 0..m.div_ceil(t.rows) {
                    let rows = t.rows.min(m - block * t.rows);
                    // SAFETY: the tile's rows and columns lie inside `out`.
                    let c = unsafe { c.0.add(block * t.rows * n + panel * t.width) };
                    tile(Tile { panel, block, k0, run, rows, cols, c });
                }
            }
        }
        if relu {
            let (first, last) = (mine.start * t.width, (mine.end * t.width).min(n));
            for row in 0..m {
                // SAFETY: this task alone writes columns `first .. last` of every row.
                let y = unsafe { std::slice::from_raw_parts_mut(c.0.add(row * n + first), last - first) };
                y.iter_mut().for_each(|v| *v = v.max(0.0));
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

/// A `[out, inner]` weight (row-major) as `width`-column panels
/// `[out/width][inner][width]`, the last one padded with zeros.
pub(super) fn pack_panels(w: &[f32], out: usize, inner: usize, width: usize) -> Aligned<f32> {
    let mut panels = Aligned::zeros(out.div_ceil(width) * inner * width);
    for (p, panel) in panels.as_mut_slice().chunks_exact_mut(inner * width).enumerate() {
        for j in 0..width.min(out - p * width) {
            let row = &w[(p * width + j) * inner..][..inner];
            for (k, &x) in row.iter().enumerate() {
                panel[k * width + j] = x;
            }
        }
    }
    panels
}

/// `tile[i][j] += Σₖ rows[k][i] · panel[k][j]` for the first `rows` × `cols`
/// of a 6 × 16 tile whose rows are `ld` apart.
fn tile_product(rows_k: &[f32], panel_k: &[f32], tile: *mut f32, ld: usize, rows: usize, cols: usize) {
    debug_assert_eq!(rows_k.len() / ROWS, panel_k.len() / PANEL);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `PackedWeight::with_kernel` only packs these panels where the CPU has AVX2 and FMA;
    // the slices hold `run` steps of 6 and 16 values.
    unsafe {
        avx2::tile_product(rows_k, panel_k, tile, ld, rows, cols)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("PackedWeight::with_kernel packs nothing off x86-64: {:p} {ld} {rows} {cols}", tile)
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
        let kernels: Vec<Isa> = [Isa::Avx2, Isa::Avx512].into_iter().filter(|&i| i <= Isa::detected()).collect();
        if kernels.is_empty() {
            eprintln!("SKIPPED: this CPU has no AVX2/FMA, so the BLAS path runs instead");
            return;
        }
        for isa in kernels {
            let pack = |w: &Tensor| PackedWeight::with_kernel(w, Precision::F32, isa).unwrap().unwrap();
            let want_kernel = if isa == Isa::Avx2 { dispatch::AVX2_F32 } else { dispatch::AVX512_F32 };
            assert_eq!(pack(&r(&[16, 4])).kernel(), want_kernel);
            // Partial panels and row blocks, several inner-dimension runs, a batch.
            for (batch, m, k, n) in [(1, 100, 512, 48), (2, 7, 1030, 20), (1, 1, 5, 16), (3, 13, 64, 33)] {
                let (x, w) = (r(&[batch, m, k]), r(&[n, k]));
                let packed = pack(&w);
                let plain = x.broadcast_matmul(&w.t().unwrap()).unwrap();
                let tol = 1e-5 * k as f32;
                let b = r(&[n]);
                let got = packed.forward(&x, RowBias::Vector(&b), false).unwrap();
                assert_eq!(got.dims(), &[batch, m, n]);
                assert!(max_diff(&got, &plain.broadcast_add(&b).unwrap()) < tol, "{isa:?} {m}x{k}x{n}");
                // A bias per position, repeating for each batch item; ReLU.
                let per_position = r(&[m, n]);
                let got = packed.forward(&x, RowBias::PerPosition(&per_position), true).unwrap();
                let want = plain.broadcast_add(&per_position).unwrap().relu().unwrap();
                assert!(max_diff(&got, &want) < tol, "{isa:?} {m}x{k}x{n}, per position");
            }
            let packed = pack(&r(&[8, 4]));
            let e = packed.forward(&r(&[2, 5]), RowBias::Vector(&r(&[8])), false).unwrap_err().to_string();
            assert!(e.contains("[2, 5]") && e.contains("[8, 4]"), "{e}");
            assert!(packed.forward(&r(&[2, 4]), RowBias::Vector(&r(&[7])), false).is_err());
            assert!(packed.forward(&r(&[3, 4]), RowBias::PerPosition(&r(&[2, 8])), false).is_err());
        }
        assert!(PackedWeight::with_kernel(&r(&[8, 4]), Precision::F32, Isa::Off).unwrap().is_none());
    }

    #[test]
    fn bf16_panels_where_the_cpu_has_them_else_f32() {
        let dev = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1f32, s, &dev).unwrap();
        let (x, w, b) = (r(&[2, 30, 300]), r(&[40, 300]), r(&[40]));
        let Some(packed) = PackedWeight::with_precision(&w, Precision::Bf16).unwrap() else {
            // Said aloud: no bf16 here, and BLAS computes f32 products.
            eprintln!("SKIPPED: this CPU has no AVX512-BF16 and its f32 products go through BLAS");
            return;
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
