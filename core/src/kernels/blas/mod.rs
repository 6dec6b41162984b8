//! Matrix products through the system's OpenBLAS when one is installed.
//!
//! candle's CPU matrix product (the `gemm` crate) reaches about 40 GFLOPS on
//! this project's 2-core reference machine; OpenBLAS's `sgemm` reaches
//! 150–280 on the same cores. The library is opened at run time, so nothing
//! links against it: without it (or with `FORESIGHT_BLAS=off`) every product
//! falls back to candle's. `FORESIGHT_BLAS=/path/to/libblas.so` picks another
//! CBLAS library.
//!
//! [`matmul`] has `broadcast_matmul`'s semantics and gradient, so the policy
//! and the tokenizer train through it too.

use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

mod affine;
mod aligned;
mod avx2;
mod bf16;
mod dispatch;
mod general;
mod packed;
mod wide;
pub use affine::{linear, linear_relu, with_bias, Bias};
pub use bf16::Precision;
pub use dispatch::{f32_kernel, Isa};
pub use general::{general_kernel_name, general_products, GeneralProduct};
pub use packed::{PackedWeight, RowBias};

pub(crate) const ROW_MAJOR: c_int = 101;
pub(crate) const NO_TRANS: c_int = 111;
pub(crate) const TRANS: c_int = 112;

pub(crate) type Sgemm = unsafe extern "C" fn(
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
);

struct Library {
    sgemm: Sgemm,
    name: String,
    /// OpenBLAS's kernel set (`openblas_get_corename`), where it says.
    core: Option<String>,
}

fn library() -> Option<&'static Library> {
    static LIBRARY: OnceLock<Option<Library>> = OnceLock::new();
    LIBRARY.get_or_init(open).as_ref()
}

fn open() -> Option<Library> {
    let candidates = match std::env::var("FORESIGHT_BLAS") {
        Ok(v) if v == "off" || v == "0" => return None,
        Ok(path) if !path.is_empty() => vec![path],
        _ => vec!["libopenblas.so.0".to_string(), "libopenblas.so".to_string()],
    };
    for path in candidates {
        let Ok(c_path) = CString::new(path.clone()) else { continue };
        // SAFETY: dlopen/dlsym with NUL-terminated names; the handle is never
        // closed, so the function pointers stay valid for the process.
        unsafe {
            let handle = libc::dlopen(c_path.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL);
            if handle.is_null() {
                if std::env::var_os("FORESIGHT_BLAS").is_some() {
                    tracing::warn!("FORESIGHT_BLAS={path} cannot be opened; using candle's matrix product");
                }
                continue;
            }
            let symbol = |name: &CStr| libc::dlsym(handle, name.as_ptr());
            let sgemm = symbol(c"cblas_sgemm");
            if sgemm.is_null() {
                tracing::warn!("{path} has no cblas_sgemm; using candle's matrix product");
                continue;
            }
            let set_threads = symbol(c"openblas_set_num_threads");
            // One thread: the products are spread over candle's rayon pool.
            if !set_threads.is_null() {
                let set: unsafe extern "C" fn(c_int) = std::mem::transmute(set_threads);
                set(1);
            }
            let corename = symbol(c"openblas_get_corename");
            let core = (!corename.is_null()).then(|| {
                let get: unsafe extern "C" fn() -> *const c_char = std::mem::transmute(corename);
                CStr::from_ptr(get()).to_string_lossy().into_owned()
            });
            let name = match (&core, std::env::var("OPENBLAS_CORETYPE")) {
                (None, _) => path.clone(),
                // A pinned core may be older than the CPU (some machines pin
                // `Haswell` for reproducible sums): the report says so.
                (Some(core), Ok(pinned)) if !pinned.is_empty() => {
                    format!("OpenBLAS ({core}, pinned by OPENBLAS_CORETYPE)")
                }
                (Some(core), _) => format!("OpenBLAS ({core})"),
            };
            return Some(Library { sgemm: std::mem::transmute::<*mut c_void, Sgemm>(sgemm), name, core });
        }
    }
    None
}

/// `cblas_sgemm`'s signature for kernels that call it directly: the open
/// library's, or where [`dispatch::general_kernel`] picks the AVX-512 tile,
/// [`general::sgemm`] (which hands the library what the tile does not take).
pub(crate) fn sgemm() -> Option<Sgemm> {
    let library = library_sgemm()?;
    Some(match dispatch::general_kernel() {
        Isa::Avx512 => general::sgemm,
        Isa::Avx2 | Isa::Off => library,
    })
}

/// The open library's own `cblas_sgemm`.
fn library_sgemm() -> Option<Sgemm> {
    library().map(|lib| lib.sgemm)
}

/// Whether the library is open and all of `ts` are f32 tensors on the CPU:
/// what every kernel here needs.
pub(crate) fn on_blas(ts: &[&Tensor]) -> bool {
    library().is_some() && ts.iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// Whether the open library multiplies with AVX-512 kernels (OpenBLAS's
/// `SkylakeX`, `Cooperlake`, `SapphireRapids`), which [`dispatch`] prefers
/// to the packed f32 tiles.
fn library_runs_avx512() -> bool {
    const AVX512_CORES: [&str; 3] = ["skylakex", "cooperlake", "sapphirerapids"];
    library()
        .and_then(|lib| lib.core.as_deref())
        .is_some_and(|core| AVX512_CORES.contains(&core.to_lowercase().as_str()))
}

/// What computes the policy's f32 decoder products here, for reports.
pub fn f32_kernel_name() -> String {
    match dispatch::f32_kernel() {
        Isa::Off => backend(),
        Isa::Avx2 => dispatch::AVX2_F32.into(),
        Isa::Avx512 => dispatch::AVX512_F32.into(),
    }
}

/// What computes the CPU matrix products, for reports and benchmarks.
pub fn backend() -> String {
    match library() {
        Some(lib) => lib.name.clone(),
        None => "candle gemm".to_string(),
    }
}

/// `a.broadcast_matmul(b)`, through OpenBLAS for f32 tensors on the CPU.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !on_blas(&[a, b]) {
        return a.broadcast_matmul(b);
    }
    let (ra, rb) = (a.rank(), b.rank());
    // The ops below read `k` from `a` alone: the shapes are checked here.
    if ra < 2 || rb < 2 || a.dim(ra - 1)? != b.dim(rb - 2)? {
        candle_core::bail!("matmul: shapes {:?} and {:?} do not multiply", a.dims(), b.dims());
    }
    match (ra, rb) {
        // A weight shared by a batch (a linear layer): one product over all rows.
        (r, 2) if r > 2 && a.is_contiguous() => {
            let (m, k) = (a.dims()[..r - 1].iter().product::<usize>(), a.dim(r - 1)?);
            let mut out = a.dims()[..r - 1].to_vec();
            out.push(b.dim(1)?);
            matrix_view(a.reshape((m, k))?)?.apply_op2(&matrix_view(b.clone())?, Sgemm32)?.reshape(out)
        }
        // A kernel shared by a batch (a convolution), or equal batches: no
        // broadcast copy, whose gradient candle would reduce slowly.
        _ if ra == 2 || rb == 2 || a.dims()[..ra - 2] == b.dims()[..rb - 2] => {
            matrix_view(a.clone())?.apply_op2(&matrix_view(b.clone())?, Sgemm32)
        }
        _ => {
            let (a_shape, b_shape) = broadcast_shapes(a.dims(), b.dims())?;
            let a = matrix_view(a.broadcast_as(a_shape)?)?;
            let b = matrix_view(b.broadcast_as(b_shape)?)?;
            a.apply_op2(&b, Sgemm32)
        }
    }
}

/// `Σᵢ x[i] · y[i]` over the batch dimensions of `x` `[…, p, q]` and `y`
/// `[…, q, r]`: the gradient of a matrix shared by a batch.
fn sum_of_products(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    matrix_view(x.clone())?.apply_op2_no_bwd(&matrix_view(y.clone())?, &SumOfProducts)
}

/// Both operands' shapes with their batch dimensions broadcast to one another.
fn broadcast_shapes(a: &[usize], b: &[usize]) -> Result<(Vec<usize>, Vec<usize>)> {
    let (ba, bb) = (&a[..a.len() - 2], &b[..b.len() - 2]);
    let rank = ba.len().max(bb.len());
    let mut batch = vec![1; rank];
    for (i, d) in batch.iter_mut().enumerate() {
        let x = if i + ba.len() >= rank { ba[i + ba.len() - rank] } else { 1 };
        let y = if i + bb.len() >= rank { bb[i + bb.len() - rank] } else { 1 };
        *d = match (x, y) {
            (x, y) if x == y || y == 1 => x,
            (1, y) => y,
            _ => candle_core::bail!("matmul: batch dimensions of {a:?} and {b:?} do not broadcast"),
        };
    }
    let with = |m: &[usize]| batch.iter().chain(&m[m.len() - 2..]).copied().collect::<Vec<_>>();
    Ok((with(a), with(b)))
}

/// A copy only when the last two dimensions are neither row- nor column-major.
fn matrix_view(t: Tensor) -> Result<Tensor> {
    let rank = t.rank();
    let (rows, cols) = (t.dims()[rank - 2], t.dims()[rank - 1]);
    let (sr, sc) = (t.stride()[rank - 2], t.stride()[rank - 1]);
    match leading_dimension(rows, cols, sr, sc) {
        Some(_) => Ok(t),
        None => t.contiguous(),
    }
}

/// `(transposed, leading dimension)` of a `rows × cols` matrix with strides
/// `(sr, sc)`, if BLAS can read it in place.
fn leading_dimension(rows: usize, cols: usize, sr: usize, sc: usize) -> Option<(bool, usize)> {
    if (sc == 1 || cols == 1) && (rows == 1 || sr >= cols.max(1)) {
        Some((false, if rows == 1 { cols.max(1) } else { sr }))
    } else if (sr == 1 || rows == 1) && (cols == 1 || sc >= rows.max(1)) {
        Some((true, if cols == 1 { rows.max(1) } else { sc }))
    } else {
        None
    }
}

struct Sgemm32;

/// One `m × n × k` product of a batch, with its operands' layouts.
#[derive(Clone, Copy)]
struct Product {
    ta: bool,
    tb: bool,
    m: usize,
    n: usize,
    k: usize,
    lda: usize,
    ldb: usize,
}

/// Rows or columns `range` of batch entry `batch`'s product.
struct Tile {
    batch: usize,
    split_rows: bool,
    range: std::ops::Range<usize>,
}

/// An output buffer shared by parallel tasks.
pub(crate) struct OutPtr(pub(crate) *mut f32);
// SAFETY: every user has each task write only its own part of the output
// (a tile's rows or columns, an attention head's columns).
unsafe impl Sync for OutPtr {}

/// Products below this many multiply-adds run on one thread.
const SPLIT_WORK: usize = 1 << 18;

impl Product {
    /// The product of `l1` and `l2` (either may lack the batch dimensions:
    /// one matrix for every entry), and the batch dimensions.
    fn of(l1: &Layout, l2: &Layout) -> Result<(Self, Vec<usize>)> {
        let (r1, r2) = (l1.dims().len(), l2.dims().len());
        let (m, k) = (l1.dims()[r1 - 2], l1.dims()[r1 - 1]);
        let n = l2.dims()[r2 - 1];
        let (ta, lda) = leading_dimension(m, k, l1.stride()[r1 - 2], l1.stride()[r1 - 1])
            .ok_or_else(|| candle_core::Error::Msg("sgemm: left operand not in matrix layout".into()))?;
        let (tb, ldb) = leading_dimension(k, n, l2.stride()[r2 - 2], l2.stride()[r2 - 1])
            .ok_or_else(|| candle_core::Error::Msg("sgemm: right operand not in matrix layout".into()))?;
        for d in [m, n, k, lda, ldb] {
            if d > c_int::MAX as usize {
                candle_core::bail!("sgemm: dimension {d} exceeds BLAS's 32-bit range");
            }
        }
        let batch = if r1 >= r2 { &l1.dims()[..r1 - 2] } else { &l2.dims()[..r2 - 2] };
        Ok((Self { ta, tb, m, n, k, lda, ldb }, batch.to_vec()))
    }

    /// OpenBLAS runs single-threaded inside candle's rayon pool: a second
    /// pool of spinning BLAS threads on the same cores cost about a fifth of
    /// the policy's time. Batches spread over the threads; a lone large
    /// product splits along its longer side.
    fn tiles(&self, batches: usize, threads: usize) -> Vec<Tile> {
        let (m, n) = (self.m, self.n);
        if m * n == 0 {
            return vec![];
        }
        let split_rows = m >= n;
        let long = m.max(n);
        let parts =
            if batches >= threads || m * n * self.k < SPLIT_WORK { 1 } else { threads.div_ceil(batches).min(long) };
        let mut tiles = Vec::with_capacity(batches * parts);
        for batch in 0..batches {
            for p in 0..parts {
                let range = long * p / parts..long * (p + 1) / parts;
                tiles.push(Tile { batch, split_rows, range });
            }
        }
        tiles
    }

    /// `c = a·b + beta·c` for the tile's part; `a`, `b` and `c` start at
    /// its batch entry.
    unsafe fn run(&self, sgemm: Sgemm, tile: &Tile, a: &[f32], b: &[f32], c: *mut f32, beta: f32) {
        let Product { ta, tb, m, n, k, lda, ldb } = *self;
        let (r, len) = (tile.range.start, tile.range.len());
        let (a, b, c, rows, cols) = match tile.split_rows {
            true => (a.as_ptr().add(if ta { r } else { r * lda }), b.as_ptr(), c.add(r * n), len, n),
            false => (a.as_ptr(), b.as_ptr().add(if tb { r * ldb } else { r }), c.add(r), m, len),
        };
        let trans = |t: bool| if t { TRANS } else { NO_TRANS };
        sgemm(
            ROW_MAJOR,
            trans(ta),
            trans(tb),
            rows as c_int,
            cols as c_int,
            k as c_int,
            1.0,
            a,
            lda as c_int,
            b,
            ldb as c_int,
            beta,
            c,
            n as c_int,
        );
    }
}

/// Where each batch entry's matrix starts in the storage.
fn batch_offsets(l: &Layout, batches: usize) -> Vec<usize> {
    let rank = l.dims().len();
    if rank == 2 {
        return vec![l.start_offset(); batches];
    }
    let (dims, strides) = (&l.dims()[..rank - 2], &l.stride()[..rank - 2]);
    let mut index = vec![0usize; dims.len()];
    let mut offsets = Vec::with_capacity(batches);
    for _ in 0..batches {
        offsets.push(l.start_offset() + index.iter().zip(strides).map(|(i, s)| i * s).sum::<usize>());
        for d in (0..index.len()).rev() {
            index[d] += 1;
            if index[d] < dims[d] {
                break;
            }
            index[d] = 0;
        }
    }
    offsets
}

/// Both operands of a (batched) product, as the ops receive them.
struct Operands<'a> {
    sgemm: Sgemm,
    a: &'a [f32],
    b: &'a [f32],
    product: Product,
    batch_dims: Vec<usize>,
    batches: usize,
    a_at: Vec<usize>,
    b_at: Vec<usize>,
}

impl<'a> Operands<'a> {
    fn new(s1: &'a CpuStorage, l1: &Layout, s2: &'a CpuStorage, l2: &Layout) -> Result<Self> {
        let sgemm = sgemm().expect("only applied when the library is open");
        let (product, batch_dims) = Product::of(l1, l2)?;
        let batches = batch_dims.iter().product();
        let (a_at, b_at) = (batch_offsets(l1, batches), batch_offsets(l2, batches));
        Ok(Self { sgemm, a: s1.as_slice()?, b: s2.as_slice()?, product, batch_dims, batches, a_at, b_at })
    }

    /// `tile` of batch entry `i`'s product into `c` (that entry's output).
    ///
    /// # Safety
    /// `c` must hold that entry's `m × n` output and no other thread may
    /// write the tile's part of it. The offsets and leading dimensions come
    /// from layouts that candle checked against the storage.
    unsafe fn run(&self, tile: &Tile, i: usize, c: *mut f32, beta: f32) {
        self.product.run(self.sgemm, tile, &self.a[self.a_at[i]..], &self.b[self.b_at[i]..], c, beta)
    }
}

impl CustomOp2 for Sgemm32 {
    fn name(&self) -> &'static str {
        "openblas-sgemm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = Operands::new(s1, l1, s2, l2)?;
        let Product { m, n, .. } = x.product;
        // Not zeroed first: with `beta = 0` sgemm writes every entry of its
        // tile without reading it, and the tiles cover the output (the
        // zeroing was 1 % of a training step).
        let len = x.batches * m * n;
        if x.product.k == 0 {
            let mut shape = x.batch_dims;
            shape.extend([m, n]);
            return Ok((CpuStorage::F32(vec![0f32; len]), Shape::from(shape)));
        }
        let mut out = Vec::<f32>::with_capacity(len);
        let tiles = x.product.tiles(x.batches, rayon::current_num_threads());
        let c = OutPtr(out.as_mut_ptr());
        tiles.par_iter().for_each(|tile| {
            let c = &c;
            // SAFETY: tiles write disjoint parts of `out`'s allocation.
            unsafe { x.run(tile, tile.batch, c.0.add(tile.batch * m * n), 0.0) }
        });
        // SAFETY: every entry was written above.
        unsafe { out.set_len(len) };
        let mut shape = x.batch_dims;
        shape.extend([m, n]);
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(&self, a: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        product_grads(a, b, grad)
    }
}

/// The gradients of `a · b`; a matrix shared by a batch gets the batch's sum.
/// None for an operand that no gradient reaches (an image's patches in the
/// first convolution: that product was a tenth of the backbone's backward).
fn product_grads(a: &Tensor, b: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let (ra, rb) = (a.rank(), b.rank());
    let grad_a = match (a.track_op(), ra < rb) {
        (false, _) => None,
        (true, true) => Some(sum_of_products(grad, &b.t()?)?),
        (true, false) => Some(matmul(grad, &b.t()?)?),
    };
    let grad_b = match (b.track_op(), rb < ra) {
        (false, _) => None,
        (true, true) => Some(sum_of_products(&a.t()?, grad)?),
        (true, false) => Some(matmul(&a.t()?, grad)?),
    };
    Ok((grad_a, grad_b))
}

struct SumOfProducts;

impl CustomOp2 for SumOfProducts {
    fn name(&self) -> &'static str {
        "openblas-sum-of-products"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = Operands::new(s1, l1, s2, l2)?;
        let (Product { m, n, .. }, batches) = (x.product, x.batches);
        // Each thread sums its share of the batch into its own matrix.
        let threads = rayon::current_num_threads().clamp(1, batches.max(1));
        let whole = Tile { batch: 0, split_rows: true, range: 0..m };
        let partial: Vec<Vec<f32>> = (0..threads)
            .into_par_iter()
            .map(|t| {
                let mut c = vec![0f32; m * n];
                for (j, i) in (batches * t / threads..batches * (t + 1) / threads).enumerate() {
                    let beta = if j == 0 { 0.0 } else { 1.0 };
                    // SAFETY: `c` is this thread's own.
                    unsafe { x.run(&whole, i, c.as_mut_ptr(), beta) }
                }
                c
            })
            .collect();
        let out = partial.into_iter().reduce(|mut sum, p| {
            sum.iter_mut().zip(&p).for_each(|(s, v)| *s += v);
            sum
        });
        Ok((CpuStorage::F32(out.expect("at least one thread")), Shape::from((m, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;
    use candle_core::{Device, Var};

    #[test]
    fn products_match_candles_for_every_layout() {
        let dev = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1f32, s, &dev).unwrap();
        let cases: Vec<(Tensor, Tensor)> = vec![
            (r(&[5, 7]), r(&[7, 3])),
            (r(&[7, 5]).t().unwrap(), r(&[7, 3])),
            (r(&[5, 7]), r(&[3, 7]).t().unwrap()),
            (r(&[2, 4, 5, 7]), r(&[2, 4, 7, 3])),
            (r(&[4, 5, 7]), r(&[7, 3])),
            (r(&[6, 7]), r(&[3, 7, 2])),
            (r(&[2, 7, 5]).transpose(1, 2).unwrap(), r(&[2, 3, 7]).transpose(1, 2).unwrap()),
            (r(&[1, 7]), r(&[7, 1])),
            (r(&[3, 4, 7]).narrow(1, 1, 2).unwrap(), r(&[7, 9]).narrow(1, 2, 4).unwrap()),
            // Neither row- nor column-major: copied first.
            (r(&[2, 5, 3, 7]).permute((1, 0, 2, 3)).unwrap().reshape((5, 6, 7)).unwrap(), r(&[7, 2])),
        ];
        // Shapes that do not multiply are errors, not panics.
        assert!(matmul(&r(&[7]), &r(&[7, 3])).is_err());
        assert!(matmul(&r(&[5, 7]), &r(&[6, 3])).is_err());
        assert!(matmul(&r(&[2, 5, 7]), &r(&[3, 7, 3])).is_err());
        for (i, (a, b)) in cases.iter().enumerate() {
            let want = a.broadcast_matmul(b).unwrap();
            let got = matmul(a, b).unwrap();
            assert_eq!(got.dims(), want.dims(), "case {i}");
            assert!(max_diff(&got, &want) < 1e-4, "case {i}");
        }
    }

    /// The bootstrap installs OpenBLAS, so these tests exercise it and not
    /// the fallback (unless a run switches it off on purpose).
    #[test]
    fn openblas_is_found_where_installed() {
        if std::env::var("FORESIGHT_BLAS").is_err() {
            assert!(backend().starts_with("OpenBLAS"), "backend {}", backend());
        }
    }

    /// A matrix shared by a batch (a convolution's kernel, a weight under a
    /// non-contiguous input) gets the batch's summed gradient.
    #[test]
    fn shared_operands_get_summed_gradients() {
        let dev = Device::Cpu;
        let v = |s: &[usize]| Var::from_tensor(&Tensor::randn(0f32, 1f32, s, &dev).unwrap()).unwrap();
        let cases = [
            (v(&[4, 7]), v(&[3, 7, 5]), false),
            (v(&[2, 3, 5, 7]), v(&[7, 4]), false),
            (v(&[3, 7, 5]), v(&[7, 4]), true),
        ];
        for (i, (a, b, transpose_a)) in cases.iter().enumerate() {
            let x = match transpose_a {
                true => a.as_tensor().transpose(1, 2).unwrap(),
                false => a.as_tensor().clone(),
            };
            let ours = matmul(&x, b.as_tensor()).unwrap();
            let theirs = x.broadcast_matmul(b.as_tensor()).unwrap();
            assert!(max_diff(&ours, &theirs) < 1e-4, "case {i}");
            let weight = Tensor::randn(0f32, 1f32, ours.dims(), &dev).unwrap();
            let g1 = (&ours * &weight).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (&theirs * &weight).unwrap().sum_all().unwrap().backward().unwrap();
            for t in [a, b] {
                let (x, y) = (g1.get(t.as_tensor()).unwrap(), g2.get(t.as_tensor()).unwrap());
                assert_eq!(x.dims(), t.dims(), "case {i}");
                assert!(max_diff(x, y) < 1e-3, "case {i}");
            }
        }
    }

    #[test]
    fn layouts_blas_reads_in_place() {
        assert_eq!(leading_dimension(5, 7, 7, 1), Some((false, 7)));
        assert_eq!(leading_dimension(5, 7, 9, 1), Some((false, 9)));
        assert_eq!(leading_dimension(5, 7, 1, 5), Some((true, 5)));
        assert_eq!(leading_dimension(5, 7, 3, 15), None);
        assert_eq!(leading_dimension(1, 7, 0, 1), Some((false, 7)));
    }
}
