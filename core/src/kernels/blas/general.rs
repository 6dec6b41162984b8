//! General f32 products on the AVX-512 tile: a one-thread `cblas_sgemm`
//! (row-major, either operand transposed, any `alpha` and `beta`) for CPUs
//! whose BLAS library runs older kernels than the CPU has: OpenBLAS pinned
//! to `Haswell` by `OPENBLAS_CORETYPE` (this project's CI machine), or a
//! build that does not know the CPU. [`super::dispatch`] says where it runs.
//!
//! The packed kernels of [`super::packed`] prepare a frozen weight once;
//! here both operands change every call (a convolution's patches, a
//! gradient). Each call copies `op(A)` into 12-row blocks, and reads
//! `op(B)` where it lies when its rows are `b`'s rows (a convolution's
//! forward product and patch gradient); a transposed `b` is copied into
//! 32-column panels, or for a long inner dimension and few rows of `a` (a
//! convolution's kernel gradient, over a band's pixels) the product is
//! taken as dot products of rows instead ([`dots`]). Products too small for
//! the copies to pay go to the library ([`TILE_WORK`]).
//!
//! `foresight bench products` times it beside the library at the
//! backbone's convolutions (figures in `docs/performance.md`).

use std::cell::RefCell;
use std::ffi::c_int;

use candle_core::Result;

use super::aligned::Aligned;
use super::dispatch::{self, Isa};
use super::wide::PANEL;
use super::{backend, library, Sgemm, NO_TRANS, ROW_MAJOR, TRANS};

/// Rows of `op(A)` per block: the tile's.
const ROWS: usize = 12;
/// Inner steps per tile: a panel's run (32 KiB) stays in L1 while every
/// block passes over it, and all blocks' runs (`m` KiB) stay in L2.
const K_RUN: usize = 256;

/// Products of fewer multiply-adds go to the library, where the copies and
/// partial tiles would outweigh the wider vectors. Not tuned: the smallest
/// products `bench products` times (the `tiny` preset's, from 0.2 M) are
/// above it.
pub(super) const TILE_WORK: usize = 1 << 15;

thread_local! {
    /// Each thread's packed blocks and panels, kept between calls: a fresh
    /// buffer per call would fault in its pages every time.
    static PACKED: RefCell<(Aligned<f32>, Aligned<f32>)> =
        RefCell::new((Aligned::zeros(0), Aligned::zeros(0)));
}

/// `c = alpha · op(a) · op(b) + beta · c` as `cblas_sgemm` computes it
/// (its signature, so that every kernel that calls BLAS can call this), on
/// the calling thread; the library takes what the tile does not (small
/// products, column-major order).
///
/// # Safety
/// As for `cblas_sgemm`: the operands hold what their sizes and leading
/// dimensions say, and no other thread touches `c`'s `m × n`. The CPU has
/// AVX-512F and a library is open ([`super::dispatch`] checks both before
/// choosing this).
#[allow(clippy::too_many_arguments)]
pub(super) unsafe extern "C" fn sgemm(
    order: c_int,
    trans_a: c_int,
    trans_b: c_int,
    m: c_int,
    n: c_int,
    k: c_int,
    alpha: f32,
    a: *const f32,
    lda: c_int,
    b: *const f32,
    ldb: c_int,
    beta: f32,
    c: *mut f32,
    ldc: c_int,
) {
    let [mu, nu, ku, lda_u, ldb_u, ldc_u] = [m, n, k, lda, ldb, ldc].map(|d| d.max(0) as usize);
    let known = |t: c_int| t == NO_TRANS || t == TRANS;
    if order != ROW_MAJOR || mu * nu * ku < TILE_WORK || !known(trans_a) || !known(trans_b) {
        let library = super::library_sgemm().expect("chosen only where a library is open");
        return library(order, trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
    }
    // With `beta = 0` the first inner run's tiles store their sums instead
    // of adding them: `c` may hold NaN then, and is not read.
    let store = beta == 0.0 && alpha != 0.0;
    if !store && beta != 1.0 {
        scale(beta, (mu, nu), c, ldc_u);
    }
    if alpha == 0.0 {
        return;
    }
    let a = Operand { at: a, ld: lda_u, transposed: trans_a == TRANS };
    let b = Operand { at: b, ld: ldb_u, transposed: trans_b == TRANS };
    if !a.transposed && b.transposed && ku >= DOT_K && ku >= DOT_PER_ROW * mu {
        return dots(a, b, (mu, nu, ku), alpha, store, c, ldc_u);
    }
    PACKED.with_borrow_mut(|(blocks, panels)| {
        let blocks = a.pack(blocks, mu, ku, ROWS, alpha);
        // `op(B)`'s rows are read where they lie when they are `b`'s rows:
        // packing them would copy each value once for the `m` multiply-adds
        // it takes part in, and `m` is a convolution's 16 to 128 channels.
        let panels = match b.transposed {
            false => Panels { at: b.at, step: ldb_u, panel: PANEL },
            true => Panels { at: b.pack_transposed(panels, nu, ku, PANEL).as_ptr(), step: PANEL, panel: ku * PANEL },
        };
        multiply(blocks, panels, (mu, nu, ku), store, c, ldc_u);
    });
}

/// What computes the other f32 products (training's, the convolutions'),
/// for reports: the AVX-512 tile where [`dispatch::general_kernel`] picks it.
pub fn general_kernel_name() -> String {
    match (dispatch::general_kernel(), library()) {
        (Isa::Avx512, Some(lib)) => {
            format!("{} ({} below {} multiply-adds)", dispatch::AVX512_F32, lib.name, TILE_WORK)
        }
        _ => backend(),
    }
}

/// One way of computing general products, for `foresight bench products`:
/// the library's `sgemm`, or the AVX-512 tile ([`sgemm`]).
pub struct GeneralProduct {
    pub name: String,
    sgemm: Sgemm,
}

/// Every general-product kernel this CPU and library can run, whichever
/// [`dispatch::general_kernel`] picks.
pub fn general_products() -> Vec<GeneralProduct> {
    let Some(library) = library() else { return vec![] };
    let mut kernels = vec![GeneralProduct { name: library.name.clone(), sgemm: library.sgemm }];
    if Isa::detected() >= Isa::Avx512 {
        kernels.push(GeneralProduct { name: dispatch::AVX512_F32.into(), sgemm });
    }
    kernels
}

impl GeneralProduct {
    /// `c = op(a) · op(b) + beta · c` for row-major `a` (`m × k`, stored
    /// `k × m` when `ta`), `b` (`k × n`, or `n × k` when `tb`) and `c` (`m × n`).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        (ta, tb): (bool, bool),
        (m, n, k): (usize, usize, usize),
        a: &[f32],
        b: &[f32],
        beta: f32,
        c: &mut [f32],
    ) -> Result<()> {
        if a.len() != m * k
            || b.len() != k * n
            || c.len() != m * n
            || [m, n, k].iter().any(|&d| d > c_int::MAX as usize)
        {
            candle_core::bail!(
                "general product {m}×{n}×{k}: operands of {}, {} and {} values do not fit",
                a.len(),
                b.len(),
                c.len()
            );
        }
        let trans = |t: bool| if t { TRANS } else { NO_TRANS };
        let (lda, ldb) = (if ta { m } else { k }, if tb { k } else { n });
        let i = |x: usize| x.max(1) as c_int;
        // SAFETY: the lengths were checked against the sizes above.
        unsafe {
            (self.sgemm)(
                ROW_MAJOR,
                trans(ta),
                trans(tb),
                m as c_int,
                n as c_int,
                k as c_int,
                1.0,
                a.as_ptr(),
                i(lda),
                b.as_ptr(),
                i(ldb),
                beta,
                c.as_mut_ptr(),
                i(n),
            )
        };
        Ok(())
    }
}

/// `c *= beta` over `rows × cols`; zeros, not `0 · c`, for `beta = 0`.
unsafe fn scale(beta: f32, (rows, cols): (usize, usize), c: *mut f32, ldc: usize) {
    for i in 0..rows {
        let row = std::slice::from_raw_parts_mut(c.add(i * ldc), cols);
        match beta {
            0.0 => row.fill(0.0),
            _ => row.iter_mut().for_each(|v| *v *= beta),
        }
    }
}

/// `op(B)` as the tile reads it: panel `p`'s inner step `s` at
/// `at + p·panel + s·step`.
struct Panels {
    at: *const f32,
    step: usize,
    panel: usize,
}

/// `a · bᵀ` from this inner length on is computed as dot products of their
/// rows ([`dots`]): each dot product's sum across lanes is then a small
/// part of its work.
const DOT_K: usize = 256;

/// ... and is at least this many times `a`'s rows: below that, packing
/// `bᵀ` is the smaller cost, since each packed value serves `m` rows (the
/// third stage's `64 × 300 × 576ᵀ`: 27 GFLOPS as dot products, 71 packed).
const DOT_PER_ROW: usize = 16;

/// Inner steps per dot-product pass: six rows of `b` (48 KiB) stay in L1
/// while every row of `a` passes over them.
const DOT_RUN: usize = 2048;

/// `c += alpha · a · bᵀ` where both operands' rows run along the inner
/// dimension (a convolution's kernel gradient `dY · Pᵀ`, over a band's
/// pixels): as dot products of 4 rows of `a` with 6 of `b` at a time, read
/// where they lie. Packing `bᵀ` into panels instead transposes all of it
/// for the `m` multiply-adds (16 channels) each value then takes part in:
/// that ran at 13–20 GFLOPS against pinned OpenBLAS's 49–55 at the stem's
/// and first stage's `16 × 7040 × 147ᵀ` and `16 × 4800 × 144ᵀ`; as dot
/// products, 87–90 against its 61–64 (in a faster spell of the machine).
unsafe fn dots(
    a: Operand,
    b: Operand,
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    store: bool,
    c: *mut f32,
    ldc: usize,
) {
    for k0 in (0..k).step_by(DOT_RUN) {
        let run = DOT_RUN.min(k - k0);
        for j0 in (0..n).step_by(6) {
            // Rows past the end repeat the last one; their sums are dropped.
            let b_rows: [*const f32; 6] = std::array::from_fn(|j| b.at.add((j0 + j).min(n - 1) * b.ld + k0));
            for i0 in (0..m).step_by(4) {
                let a_rows: [*const f32; 4] = std::array::from_fn(|i| a.at.add((i0 + i).min(m - 1) * a.ld + k0));
                let sums = avx512::dot_tile(a_rows, b_rows, run);
                for (i, row) in sums.iter().enumerate().take(m - i0) {
                    for (j, sum) in row.iter().enumerate().take(n - j0) {
                        let c = c.add((i0 + i) * ldc + j0 + j);
                        *c = alpha * sum + if store && k0 == 0 { 0.0 } else { *c };
                    }
                }
            }
        }
    }
}

/// A row-major matrix operand, read as `op(X)`.
#[derive(Clone, Copy)]
struct Operand {
    at: *const f32,
    ld: usize,
    transposed: bool,
}

impl Operand {
    /// `op(X)[i][kk]`.
    unsafe fn at(&self, i: usize, kk: usize) -> *const f32 {
        match self.transposed {
            false => self.at.add(i * self.ld + kk),
            true => self.at.add(kk * self.ld + i),
        }
    }

    /// `scale · op(X)` (`rows × k`) as blocks `[rows/width][k][width]`, the
    /// last one padded with zeros, in `buf` (grown when it is too small).
    unsafe fn pack<'b>(&self, buf: &'b mut Aligned<f32>, rows: usize, k: usize, width: usize, scale: f32) -> &'b [f32] {
        let len = rows.div_ceil(width) * k * width;
        if buf.as_slice().len() < len {
            *buf = Aligned::zeros(len);
        }
        let out = &mut buf.as_mut_slice()[..len];
        for (blk, block) in out.chunks_exact_mut(k * width).enumerate() {
            let first = blk * width;
            let live = width.min(rows - first);
            for (kk, step) in block.chunks_exact_mut(width).enumerate() {
                if self.transposed {
                    // `op(X)[first..][kk]` is a contiguous run of row `kk`.
                    let run = std::slice::from_raw_parts(self.at(first, kk), live);
                    step[..live].iter_mut().zip(run).for_each(|(v, x)| *v = scale * x);
                } else {
                    // One value of each of `live` rows: those rows' lines
                    // stay in L1 across the next fifteen steps.
                    for (i, v) in step[..live].iter_mut().enumerate() {
                        *v = scale * *self.at(first + i, kk);
                    }
                }
                step[live..].fill(0.0);
            }
        }
        out
    }

    /// `op(X)` (`k × cols`) as panels `[cols/width][k][width]`: its
    /// transpose's blocks ([`Self::pack`]).
    unsafe fn pack_transposed<'b>(&self, buf: &'b mut Aligned<f32>, cols: usize, k: usize, width: usize) -> &'b [f32] {
        Operand { transposed: !self.transposed, ..*self }.pack(buf, cols, k, width, 1.0)
    }
}

/// `c += blocks · panels` (`m × n`, `k` inner steps) tile by tile, one
/// inner run at a time across every panel and block; the first run's
/// tiles are stored instead when `store`.
unsafe fn multiply(
    blocks: &[f32],
    panels: Panels,
    (m, n, k): (usize, usize, usize),
    store: bool,
    c: *mut f32,
    ldc: usize,
) {
    for k0 in (0..k).step_by(K_RUN) {
        let run = K_RUN.min(k - k0);
        for panel in 0..n.div_ceil(PANEL) {
            let cols = PANEL.min(n - panel * PANEL);
            let b = panels.at.add(panel * panels.panel + k0 * panels.step);
            for block in 0..m.div_ceil(ROWS) {
                let rows = ROWS.min(m - block * ROWS);
                let a = blocks[(block * k + k0) * ROWS..][..run * ROWS].as_ptr();
                let tile = c.add(block * ROWS * ldc + panel * PANEL);
                avx512::tile(a, (b, panels.step), run, (tile, ldc), (rows, cols), store && k0 == 0);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::super::wide::avx512::add_into;
    use super::{PANEL, ROWS};

    /// `tile[i][j] += Σₛ a[s·12 + i] · b[s·step + j]` over `steps` inner
    /// steps (`=` where `store`), for the first `rows` × `cols` of a 12 × 32
    /// tile whose rows are `ld` apart. Only the live rows are multiplied (a
    /// partial block padded to 12 rows cost a convolution of 16 channels a
    /// third of its multiply-adds), and only one vector of columns where
    /// `cols` fits in it. `b` is loaded masked to `cols`: its rows may end
    /// at the operand's end.
    pub(super) unsafe fn tile(
        a: *const f32,
        b: (*const f32, usize),
        steps: usize,
        c: (*mut f32, usize),
        (rows, cols): (usize, usize),
        store: bool,
    ) {
        macro_rules! rows {
            ($($r:literal)*) => {
                match (rows, cols > 16) {
                    $(($r, true) => tile_rows::<$r, 2>(a, b, steps, c, cols, store),)*
                    $(($r, false) => tile_rows::<$r, 1>(a, b, steps, c, cols, store),)*
                    _ => unreachable!("a block has 1 to 12 rows"),
                }
            };
        }
        rows!(1 2 3 4 5 6 7 8 9 10 11 12)
    }

    /// `Σₖ a[i][k] · b[j][k]` over `k` values for each of 4 rows `a[i]`
    /// and 6 rows `b[j]`: 24 accumulators, then each one's lanes summed.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dot_tile(a: [*const f32; 4], b: [*const f32; 6], k: usize) -> [[f32; 6]; 4] {
        let mut acc = [[_mm512_setzero_ps(); 6]; 4];
        let mut step = |at: usize, mask: __mmask16| {
            let bv: [__m512; 6] = std::array::from_fn(|j| _mm512_maskz_loadu_ps(mask, b[j].add(at)));
            for (acc, a) in acc.iter_mut().zip(a) {
                let av = _mm512_maskz_loadu_ps(mask, a.add(at));
                for (acc, bv) in acc.iter_mut().zip(bv) {
                    *acc = _mm512_fmadd_ps(av, bv, *acc);
                }
            }
        };
        for at in (0..k - k % 16).step_by(16) {
            step(at, !0);
        }
        if !k.is_multiple_of(16) {
            step(k - k % 16, ((1u32 << (k % 16)) - 1) as __mmask16);
        }
        acc.map(|row| row.map(|v| _mm512_reduce_add_ps(v)))
    }

    /// [`tile`] for `R` rows and `V` vectors of columns.
    #[target_feature(enable = "avx512f")]
    unsafe fn tile_rows<const R: usize, const V: usize>(
        mut a: *const f32,
        (mut b, step): (*const f32, usize),
        steps: usize,
        (c, ld): (*mut f32, usize),
        cols: usize,
        store: bool,
    ) {
        let lanes = |n: usize| -> __mmask16 { ((1u32 << n.min(16)) - 1) as __mmask16 };
        let masks = [lanes(cols), lanes(cols.saturating_sub(16))];
        let mut acc = [_mm512_setzero_ps(); 2 * ROWS];
        for _ in 0..steps {
            let bv: [__m512; V] = std::array::from_fn(|v| _mm512_maskz_loadu_ps(masks[v], b.add(16 * v)));
            for i in 0..R {
                let x = _mm512_set1_ps(*a.add(i));
                for (v, bv) in bv.iter().enumerate() {
                    acc[2 * i + v] = _mm512_fmadd_ps(x, *bv, acc[2 * i + v]);
                }
            }
            a = a.add(ROWS);
            b = b.add(step);
        }
        debug_assert!(cols <= PANEL);
        if !store {
            return add_into(&acc, c, ld, R, cols);
        }
        for (i, acc) in acc.chunks_exact(2).take(R).enumerate() {
            for (v, acc) in acc.iter().enumerate().take(V) {
                _mm512_mask_storeu_ps(c.add(i * ld + 16 * v), masks[v], *acc);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx512 {
    pub(super) unsafe fn dot_tile(_: [*const f32; 4], _: [*const f32; 6], _: usize) -> [[f32; 6]; 4] {
        unreachable!("chosen only where the CPU has AVX-512F, which only x86-64 has")
    }

    pub(super) unsafe fn tile(
        _: *const f32,
        _: (*const f32, usize),
        _: usize,
        _: (*mut f32, usize),
        _: (usize, usize),
        _: bool,
    ) {
        unreachable!("chosen only where the CPU has AVX-512F, which only x86-64 has")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `op(X)[i][kk]` of a row-major `x` with leading dimension `ld`.
    fn op(x: &[f32], ld: usize, transposed: bool, i: usize, kk: usize) -> f64 {
        (if transposed { x[kk * ld + i] } else { x[i * ld + kk] }) as f64
    }

    #[test]
    fn equals_the_plain_product_and_the_library() {
        let Some(library) = super::super::library_sgemm() else {
            eprintln!("SKIPPED: no BLAS library is open, so nothing calls this product");
            return;
        };
        if Isa::detected() < Isa::Avx512 {
            eprintln!("SKIPPED: this CPU has no AVX-512F, so the library computes every product");
            return;
        }
        let mut next = crate::testing::uniform(11);
        // Partial blocks and panels (one vector wide or two), several inner
        // runs, dot products over several passes, leading dimensions wider
        // than the matrices, and one product small enough for the library.
        let shapes = [
            (64, 1760, 576),
            (13, 33, 300),
            (100, 64, 600),
            (12, 32, 256),
            (7, 50, 1000),
            (5, 20, 4500),
            (20, 10, 300),
            (3, 4, 5),
        ];
        for (m, n, k) in shapes {
            for (ta, tb) in [(false, false), (false, true), (true, false), (true, true)] {
                let (lda, ldb, ldc) = (if ta { m } else { k } + 3, if tb { k } else { n } + 1, n + 5);
                let a: Vec<f32> = (0..(if ta { k } else { m }) * lda).map(|_| next()).collect();
                let b: Vec<f32> = (0..(if tb { n } else { k }) * ldb).map(|_| next()).collect();
                let c0: Vec<f32> = (0..m * ldc).map(|_| next()).collect();
                for (alpha, beta) in [(1.0, 0.0), (1.0, 1.0), (-0.5, 2.0)] {
                    let run = |f: Sgemm, c: &mut [f32]| {
                        let t = |t: bool| if t { TRANS } else { NO_TRANS };
                        let i = |x: usize| x as c_int;
                        let (pa, pb, pc) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
                        // SAFETY: the buffers hold what the sizes and leading dimensions say.
                        unsafe {
                            f(
                                ROW_MAJOR,
                                t(ta),
                                t(tb),
                                i(m),
                                i(n),
                                i(k),
                                alpha,
                                pa,
                                i(lda),
                                pb,
                                i(ldb),
                                beta,
                                pc,
                                i(ldc),
                            )
                        }
                    };
                    let mut ours = c0.clone();
                    if beta == 0.0 {
                        // What a fresh buffer may hold: `beta = 0` must not read it.
                        ours.chunks_mut(ldc).for_each(|row| row[..n].iter_mut().step_by(7).for_each(|v| *v = f32::NAN));
                    }
                    run(sgemm, &mut ours);
                    let mut theirs = c0.clone();
                    run(library, &mut theirs);
                    let case = format!("{m}×{n}×{k} ta={ta} tb={tb} α={alpha} β={beta}");
                    for i in 0..m {
                        for j in 0..ldc {
                            let got = ours[i * ldc + j] as f64;
                            if j >= n {
                                assert_eq!(got, c0[i * ldc + j] as f64, "{case}: ({i},{j}) lies outside c");
                                continue;
                            }
                            let sum: f64 = (0..k).map(|kk| op(&a, lda, ta, i, kk) * op(&b, ldb, tb, kk, j)).sum();
                            let want = alpha as f64 * sum + beta as f64 * c0[i * ldc + j] as f64;
                            let tol = 1e-6 * k as f64;
                            assert!((got - want).abs() < tol, "{case} at ({i},{j}): {got} vs {want}");
                            assert!((got - theirs[i * ldc + j] as f64).abs() < tol, "{case}: the library differs");
                        }
                    }
                }
            }
        }
    }
}
