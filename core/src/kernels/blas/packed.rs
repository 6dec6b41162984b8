//! `x · wᵀ + bias` for inference with the weight `w` prepared once: packed
//! as panels for one of this project's register-tile kernels ([`avx2`],
//! [`wide`], [`bf16`]), or kept for BLAS, whichever [`dispatch`] picks for
//! this CPU. Callers (the frozen transformer layers) do not ask which.

use std::sync::Arc;

use candle_core::{DType, Result, Storage, Tensor};
use rayon::prelude::*;

use super::aligned::Aligned;
use super::bf16::{self, Precision};
use super::dispatch::{self, Isa};
use super::{avx2, wide, OutPtr, NO_TRANS, ROW_MAJOR, TRANS};

/// A `[out, in]` weight, ready for products with it.
#[derive(Debug, Clone)]
pub struct PackedWeight {
    panels: Panels,
    out: usize,
    inner: usize,
}

#[derive(Debug, Clone)]
enum Panels {
    /// 16-column f32 panels for the AVX2 tile.
    F32(Arc<Aligned<f32>>),
    /// 32-column f32 panels for the AVX-512 tile.
    F32Wide(Arc<Aligned<f32>>),
    /// bfloat16 pair panels for the AVX512-BF16 tile.
    Bf16(Arc<Aligned<u16>>),
    /// The weight as it is (row-major), for BLAS's `sgemm`.
    Blas(Arc<Vec<f32>>),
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
    /// `w` `[out, in]` ready for this CPU's f32 kernel ([`dispatch`]), or
    /// `None` where no kernel here can run (no AVX2/FMA and no BLAS, or `w`
    /// not an f32 CPU matrix): callers keep candle's path then.
    pub fn new(w: &Tensor) -> Result<Option<Self>> {
        Self::with_precision(w, Precision::F32)
    }

    /// `w` ready for products in `precision` where this CPU computes in it,
    /// else as for [`Self::new`] ([`Precision::effective`]).
    pub fn with_precision(w: &Tensor, precision: Precision) -> Result<Option<Self>> {
        match precision.effective() {
            Precision::Bf16 => Self::with_kernel(w, Precision::Bf16, Isa::Avx512),
            Precision::F32 => Self::with_kernel(w, Precision::F32, dispatch::f32_kernel()),
        }
    }

    /// `w` packed for the widest tile up to `isa` that this CPU has (any
    /// `FORESIGHT_PACKED` aside, for benchmarks and tests), in `precision`
    /// where that tile computes in it (bf16: AVX-512 with AVX512-BF16), else
    /// in f32; [`Isa::Off`] (or no tile here) keeps it for BLAS. `None` for a
    /// `w` that is not an f32 CPU matrix, or no tile and no BLAS.
    pub fn with_kernel(w: &Tensor, precision: Precision, isa: Isa) -> Result<Option<Self>> {
        let isa = isa.min(Isa::detected());
        let blas = super::sgemm().is_some();
        if (isa == Isa::Off && !blas) || !w.device().is_cpu() || w.dtype() != DType::F32 || w.rank() != 2 {
            return Ok(None);
        }
        let (out, inner) = w.dims2()?;
        let w = w.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let panels = match isa {
            Isa::Avx512 if precision == Precision::Bf16 && bf16::cpu_has() => {
                Panels::Bf16(Arc::new(bf16::pack_weight(&w, out, inner)))
            }
            Isa::Avx512 => Panels::F32Wide(Arc::new(pack_panels(&w, out, inner, wide::PANEL))),
            Isa::Avx2 => Panels::F32(Arc::new(pack_panels(&w, out, inner, avx2::PANEL))),
            Isa::Off => Panels::Blas(Arc::new(w)),
        };
        Ok(Some(Self { panels, out, inner }))
    }

    /// The precision its products run in.
    pub fn precision(&self) -> Precision {
        match self.panels {
            Panels::F32(_) | Panels::F32Wide(_) | Panels::Blas(_) => Precision::F32,
            Panels::Bf16(_) => Precision::Bf16,
        }
    }

    /// Which kernel its products run on, for reports.
    pub fn kernel(&self) -> String {
        match self.panels {
            Panels::F32(_) => dispatch::AVX2_F32.into(),
            Panels::F32Wide(_) => dispatch::AVX512_F32.into(),
            Panels::Bf16(_) => dispatch::AVX512_BF16.into(),
            Panels::Blas(_) => super::backend(),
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
        match &self.panels {
            Panels::F32(panels) => avx2::TILE.accumulate(panels.as_slice(), x_rows, k, n, &mut out, relu)?,
            Panels::F32Wide(panels) => wide::TILE.accumulate(panels.as_slice(), x_rows, k, n, &mut out, relu)?,
            Panels::Bf16(panels) => bf16::accumulate(panels.as_slice(), x_rows, m, k, n, &mut out, relu)?,
            Panels::Blas(w) => blas_accumulate(w, x_rows, m, k, n, &mut out, relu)?,
        }
        Tensor::from_vec(out, shape, x.device())
    }
}

/// A packed product's operands as its register tile reads them: `blocks`,
/// the rows of `x` in blocks of [`Tiling::rows`], that many values per inner
/// step; `panels`, the weight's [`Tiling::width`]-column panels, `per_step`
/// values per inner step; `steps` inner steps in all.
pub(super) struct Operands<'a, A, B> {
    pub blocks: &'a [A],
    pub panels: &'a [B],
    pub per_step: usize,
    pub steps: usize,
}

/// A register tile: `tile(rows, panel, c, ld, rows, cols)` adds the
/// products of one run of a row block and a panel into the `rows` × `cols`
/// at `c`, whose rows are `ld` apart.
pub(super) type TileProduct<A, B> = unsafe fn(&[A], &[B], *mut f32, usize, usize, usize);

/// `out[i][j] += Σₖ x[i][k] · w[j][k]` over `m` rows of `n` columns by
/// `tile`, then ReLU when `relu`: the products of the packed kernels.
///
/// # Safety
/// This CPU must have the instructions `tile` is compiled for.
pub(super) unsafe fn multiply<A: Sync, B: Sync>(
    x: Operands<A, B>,
    t: Tiling,
    m: usize,
    n: usize,
    out: &mut [f32],
    relu: bool,
    tile: TileProduct<A, B>,
) {
    let (rows, per_step, steps) = (t.rows, x.per_step, x.steps);
    for_each_tile(out, m, n, steps, t, relu, |t| {
        let block = &x.blocks[(t.block * steps + t.k0) * rows..][..t.run * rows];
        let panel = &x.panels[(t.panel * steps + t.k0) * per_step..][..t.run * per_step];
        // SAFETY: the caller vouches for the CPU; the tile at `t.c` lies
        // inside `out`, and only this task writes it.
        unsafe { tile(block, panel, t.c, n, t.rows, t.cols) }
    });
}

/// An f32 register-tile kernel: the instructions it needs, how it cuts a
/// product, and its tile.
pub(super) struct F32Tile {
    pub isa: Isa,
    pub tiling: Tiling,
    pub tile: TileProduct<f32, f32>,
}

impl F32Tile {
    /// `out[i][j] += Σₖ x[i][k] · w[j][k]` over the rows of `out` (`n`
    /// columns each), with `panels` packed `tiling.width` columns wide;
    /// then ReLU when `relu`.
    pub(super) fn accumulate(
        &self,
        panels: &[f32],
        x: &[f32],
        k: usize,
        n: usize,
        out: &mut [f32],
        relu: bool,
    ) -> Result<()> {
        if Isa::detected() < self.isa {
            candle_core::bail!("packed product: this CPU lacks the {:?} its kernel is written in", self.isa);
        }
        let m = out.len() / n.max(1);
        let blocks = pack_rows(x, m, k, self.tiling.rows);
        let operands = Operands { blocks: &blocks, panels, per_step: self.tiling.width, steps: k };
        // SAFETY: the CPU has the tile's instructions (checked above).
        unsafe { multiply(operands, self.tiling, m, n, out, relu, self.tile) };
        Ok(())
    }
}

/// `fill((b, block))` for each `len`-long block of `blocks`, over the rayon
/// threads once `x` has `values` values or more. Below that one thread
/// copies: at the shipped policy's 50 × 128 inputs, waking the other thread
/// cost more than the copy, and the f32 tiles ran at half OpenBLAS's speed
/// (25-39 against 45-60 GFLOPS; 58-67 against 60-65 copying on one thread).
pub(super) fn for_each_block<T: Send>(
    blocks: &mut [T],
    len: usize,
    values: usize,
    fill: impl Fn((usize, &mut [T])) + Sync + Send,
) {
    if values < 1 << 16 {
        blocks.chunks_mut(len.max(1)).enumerate().for_each(fill);
    } else {
        blocks.par_chunks_mut(len.max(1)).enumerate().for_each(fill);
    }
}

/// Rows of `x` `[m, k]` as `rows`-row blocks `[m/rows][k][rows]`, the last
/// one padded with zeros.
pub(super) fn pack_rows(x: &[f32], m: usize, k: usize, rows: usize) -> Vec<f32> {
    let mut blocks = vec![0f32; m.div_ceil(rows) * k * rows];
    let pack = |(b, block): (usize, &mut [f32])| {
        for i in 0..rows.min(m - b * rows) {
            let row = &x[(b * rows + i) * k..][..k];
            for (kk, &v) in row.iter().enumerate() {
                block[kk * rows + i] = v;
            }
        }
    };
    for_each_block(&mut blocks, k * rows, m * k, pack);
    blocks
}

/// How a packed kernel cuts its product: `width`-column panels of the
/// weight, `rows`-row blocks of `x`, `run` inner steps per register tile.
#[derive(Debug, Clone, Copy)]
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

/// Products of fewer multiply-adds (inner steps × outputs) run on one
/// thread. At the shipped policy's 50 × 128 → 128 (0.8 M) the AVX-512 tile
/// ran at 81 GFLOPS on two threads and 138 on one: waking the other thread
/// cost more than its half of the work. From 50 × 128 → 512 (3.3 M) two
/// threads win (215 against 164).
const SPLIT_PRODUCT: usize = 1 << 20;

/// The threads a product of `work` multiply-adds is split over.
fn threads_for(work: usize) -> usize {
    if work < SPLIT_PRODUCT {
        1
    } else {
        rayon::current_num_threads()
    }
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
    let threads = threads_for(m * n * steps).min(panels).max(1);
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

/// `out[i][j] += Σₖ x[i][k] · w[j][k]` through BLAS's `sgemm` (`beta = 1`),
/// the columns split evenly over the rayon threads in runs of 16; then
/// ReLU when `relu`.
fn blas_accumulate(w: &[f32], x: &[f32], m: usize, k: usize, n: usize, out: &mut [f32], relu: bool) -> Result<()> {
    let Some(sgemm) = super::sgemm() else {
        candle_core::bail!("packed linear: no BLAS library is open");
    };
    // One column run per thread (one `sgemm` call each).
    let threads = threads_for(m * n * k).max(1);
    let width = n.div_ceil(threads).next_multiple_of(16).max(16);
    let tiling = Tiling { width, rows: m.max(1), run: k.max(1) };
    for_each_tile(out, m, n, k, tiling, relu, |t| {
        let (cols, first) = (t.cols as i32, t.panel * width);
        // SAFETY: `w` holds `n` rows of `k`, `x` `m` rows of `k`, and the
        // tile at `t.c` is `m` rows of `cols` columns `n` apart in `out`.
        unsafe {
            sgemm(
                ROW_MAJOR,
                NO_TRANS,
                TRANS,
                m as i32,
                cols,
                k as i32,
                1.0,
                x.as_ptr(),
                k as i32,
                w[first * k..].as_ptr(),
                k as i32,
                1.0,
                t.c,
                n as i32,
            )
        }
    });
    Ok(())
}

fn cpu_slice(storage: &Storage, start: usize, len: usize) -> Result<&[f32]> {
    match storage {
        Storage::Cpu(s) => Ok(&s.as_slice::<f32>()?[start..][..len]),
        _ => candle_core::bail!("packed linear: an operand is not on the CPU"),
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
        let blas = crate::kernels::blas::sgemm().is_some();
        let kernels: Vec<Isa> = [Isa::Off, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|&i| i <= Isa::detected() && (i != Isa::Off || blas))
            .collect();
        if kernels.is_empty() {
            eprintln!("SKIPPED: this CPU has no AVX2/FMA and no BLAS is open, so candle's path runs instead");
            return;
        }
        for isa in kernels {
            let pack = |w: &Tensor| PackedWeight::with_kernel(w, Precision::F32, isa).unwrap().unwrap();
            let want_kernel = match isa {
                Isa::Off => crate::kernels::blas::backend(),
                Isa::Avx2 => dispatch::AVX2_F32.into(),
                Isa::Avx512 => dispatch::AVX512_F32.into(),
            };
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
        let off = PackedWeight::with_kernel(&r(&[8, 4]), Precision::F32, Isa::Off).unwrap();
        assert_eq!(off.is_some(), blas, "BLAS keeps the weight where a library is open");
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
