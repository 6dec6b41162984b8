//! Multi-head attention in one pass, for inference on the CPU.
//!
//! Per head: `softmax(scale · q·kᵀ + mask) · v`, with q, k and v read as
//! column blocks of their `[B, L, d]` rows and the result written straight
//! into the `[B, Lq, d]` output. The composed tensor path (split heads,
//! scale, mask, softmax, merge heads) copies q, k, v and the output once
//! more and allocates a tensor per op; at the policy's 70 decoder passes per
//! chunk that was a tenth of `predict`. There is no gradient: training keeps
//! the composed path.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use crate::kernels::blas::{self, OutPtr, NO_TRANS, ROW_MAJOR, TRANS};
use multiversion::multiversion;

/// Whether [`attention`] can run here (the CPU with a BLAS library, f32).
pub fn available(x: &Tensor) -> bool {
    blas::on_blas(&[x])
}

/// An additive mask `[B|1, 1, Lq, Lk]` or `[Lq, Lk]` checked against `b`
/// items of `lq × lk` scores: contiguous, and whether it has one block per item.
pub(super) fn mask_blocks(m: &Tensor, b: usize, lq: usize, lk: usize) -> Result<(Tensor, bool)> {
    let (mb, lq_m, lk_m) = match m.dims() {
        &[mb, 1, x, y] => (mb, x, y),
        &[x, y] => (1, x, y),
        other => candle_core::bail!("attention: mask {other:?} is not [B|1, 1, Lq, Lk]"),
    };
    if (mb != 1 && mb != b) || lq_m != lq || lk_m != lk {
        candle_core::bail!("attention: mask {:?} does not fit {b} × {lq} × {lk} scores", m.dims());
    }
    Ok((m.contiguous()?, mb > 1))
}

/// `q` `[B, Lq, d]`, `k` and `v` `[B, Lk, d]` (any row and batch strides),
/// `mask` additive, `[B|1, 1, Lq, Lk + E]` or `[Lq, Lk + E]`. `extra`: keys
/// and values `[B|1, E, d]` that follow `k` and `v` (the denoising step's
/// token after the cached memory), read where they are instead of
/// concatenated. Returns `[B, Lq, d]`: the heads' outputs side by side, as
/// before the output projection.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    extra: Option<(&Tensor, &Tensor)>,
    heads: usize,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    if !available(q) {
        candle_core::bail!("attention: needs f32 tensors on the CPU and a BLAS library ({})", blas::backend());
    }
    let (b, lq, d) = q.dims3()?;
    let (bk, lk, dk) = k.dims3()?;
    if v.dims3()? != (bk, lk, dk) || bk != b || dk != d || lk == 0 || heads == 0 || d % heads != 0 {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} with {heads} heads do not fit",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    let rows = |t: &Tensor| if t.stride()[2] == 1 { Ok(t.clone()) } else { t.contiguous() };
    let extra = match extra {
        None => None,
        Some((ek, ev)) => {
            let (eb, e, ed) = ek.dims3()?;
            if ev.dims3()? != (eb, e, ed) || (eb != 1 && eb != b) || ed != d {
                candle_core::bail!(
                    "attention: extra keys {:?} and values {:?} do not fit q {:?}",
                    ek.dims(),
                    ev.dims(),
                    q.dims()
                );
            }
            Some((rows(ek)?, rows(ev)?))
        }
    };
    let lk = lk + extra.as_ref().map_or(0, |(ek, _)| ek.dim(1).unwrap_or(0));
    let mask = mask.map(|m| mask_blocks(m, b, lq, lk)).transpose()?;
    let op = FusedAttention { heads, mask, extra };
    rows(q)?.apply_op3_no_bwd(&rows(k)?, &rows(v)?, &op)
}

struct FusedAttention {
    heads: usize,
    /// The contiguous mask, and whether it has one entry per batch item.
    mask: Option<(Tensor, bool)>,
    /// Keys and values after `k` and `v`, rows contiguous.
    extra: Option<(Tensor, Tensor)>,
}

/// A `[B, L, d]` operand: its storage from the first element, row and batch strides.
struct Rows<'a> {
    data: &'a [f32],
    row: usize,
    batch: usize,
}

impl<'a> Rows<'a> {
    fn new(s: &'a CpuStorage, l: &Layout) -> Result<Self> {
        let data = &s.as_slice::<f32>()?[l.start_offset()..];
        // One batch entry shared by all (a broadcast): it repeats.
        let batch = if l.dims()[0] == 1 { 0 } else { l.stride()[0] };
        Ok(Self { data, row: l.stride()[1], batch })
    }

    fn of(s: &'a Storage, l: &Layout) -> Result<Self> {
        match s {
            Storage::Cpu(s) => Self::new(s, l),
            _ => candle_core::bail!("attention: an operand is not on the CPU"),
        }
    }

    /// Head `h`'s block of batch item `i`.
    fn head(&self, i: usize, h: usize, width: usize) -> *const f32 {
        self.data[i * self.batch + h * width..].as_ptr()
    }
}

/// [`exp_shifted`] on each `len`-long row of `scores`, the inverse sums into
/// `inverse_sums`; compiled also for AVX2 + FMA and picked at run time.
#[multiversion(targets("x86_64+avx2+fma"))]
fn exp_rows(scores: &mut [f32], len: usize, inverse_sums: &mut [f32]) {
    for (row, inv) in scores.chunks_exact_mut(len).zip(inverse_sums.iter_mut()) {
        *inv = exp_shifted(row);
    }
}

/// `row ← exp(row − max(row))`, in place, and the inverse of its sum: the
/// softmax up to a factor that [`FusedAttention`] applies to the (shorter)
/// output rows instead. Written as independent lanes so the compiler
/// vectorises it: with the scalar `f32::exp` and one running sum it was a
/// sixth of the attention's time. Masked scores weigh exactly 0 and the sum
/// is kept in f64, so a row's weights do not depend on how many masked keys
/// follow (`predict` and `imagine` agree on the actions).
#[inline(always)]
pub(super) fn exp_shifted(row: &mut [f32]) -> f32 {
    const LANES: usize = 8;
    let mut max = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (m, &x) in max.iter_mut().zip(c) {
            *m = m.max(x);
        }
    }
    let max = chunks.remainder().iter().chain(&max).copied().fold(f32::NEG_INFINITY, f32::max);
    row.iter_mut().for_each(|x| *x = exp_nonpositive(*x - max));
    let mut sum = [0f64; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (s, &x) in sum.iter_mut().zip(c) {
            *s += x as f64;
        }
    }
    let rest: f64 = chunks.remainder().iter().map(|&x| x as f64).sum();
    (1.0 / (rest + sum.iter().sum::<f64>())) as f32
}

/// `eˣ` for `x ≤ 0`, within 3e-7 (relative) of `f32::exp` above `-87`, and
/// 0 below (where `f32::exp` underflows to subnormals). Branch-free
/// arithmetic only, so loops over it vectorise: `2ⁿ · eʳ` with `n` the
/// nearest integer to `x·log₂e`, `r = x − n·ln 2` (ln 2 in two parts, so `r`
/// stays exact) and `eʳ`, `|r| ≤ ½ ln 2`, from its Taylor series.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    // 1.5·2²³: adding it rounds to an integer, which then sits in the low
    // mantissa bits (integer casts would bring branches and overflow checks).
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let clamped = x.max(-87.0);
    let rounded = clamped * std::f32::consts::LOG2_E + ROUND;
    let n = rounded - ROUND;
    let r = (clamped - n * LN2_HI) - n * LN2_LO;
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    let two_to_n = rounded.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127).wrapping_shl(23);
    let e = p * f32::from_bits(two_to_n);
    if x > -87.0 {
        e
    } else {
        0.0
    }
}

/// `Σ aᵢ·bᵢ` in independent lanes, so that it vectorises.
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let rest: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    rest + acc.iter().sum::<f32>()
}

/// Row-major `c = alpha · a · op(b) + beta · c` for `(m, n, k)`, each
/// operand a pointer and its leading dimension (`b` also whether it is
/// transposed).
///
/// # Safety
/// The blocks must lie inside their buffers, and no other thread may write
/// `c`'s block.
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    sgemm: blas::Sgemm,
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    a: (*const f32, usize),
    b: (*const f32, usize, bool),
    beta: f32,
    c: (*mut f32, usize),
) {
    let tb = if b.2 { TRANS } else { NO_TRANS };
    let i = |x: usize| x as i32;
    sgemm(ROW_MAJOR, NO_TRANS, tb, i(m), i(n), i(k), alpha, a.0, i(a.1), b.0, i(b.1), beta, c.0, i(c.1));
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "fused-attention"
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
        let sgemm = blas::sgemm().expect("`attention` checked that the library is open");
        let (b, lq, d) = l1.shape().dims3()?;
        let (q, k, v) = (Rows::new(s1, l1)?, Rows::new(s2, l2)?, Rows::new(s3, l3)?);
        let guards = self.extra.as_ref().map(|(ek, ev)| (ek.storage_and_layout(), ev.storage_and_layout()));
        let extra = match &guards {
            None => None,
            Some(((sk, kl), (sv, vl))) => Some((Rows::of(sk, kl)?, Rows::of(sv, vl)?, kl.dims()[1])),
        };
        // Keys: the memory's `lm`, then the extra ones.
        let lm = l2.dims()[1];
        let lk = lm + extra.as_ref().map_or(0, |e| e.2);
        let dh = d / self.heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let guard = self.mask.as_ref().map(|(m, per_item)| (m.storage_and_layout(), *per_item));
        let mask = match &guard {
            None => None,
            Some(((storage, layout), per_item)) => match &**storage {
                Storage::Cpu(s) => Some((&s.as_slice::<f32>()?[layout.start_offset()..], *per_item)),
                _ => candle_core::bail!("attention: the mask is not on the CPU"),
            },
        };
        let mut out = vec![0f32; b * lq * d];
        let c = OutPtr(out.as_mut_ptr());
        (0..b * self.heads).into_par_iter().for_each_init(
            || (vec![0f32; lq * lk], vec![0f32; lq]),
            |(scores, inverse_sums), task| {
                let (i, h) = (task / self.heads, task % self.heads);
                let c = &c;
                let qh = (q.head(i, h, dh), q.row);
                let s = scores.as_mut_ptr();
                // SAFETY: the blocks lie inside the operands (their layouts
                // were checked by candle) and each task writes only its own
                // `dh` columns of batch item `i`'s rows in `out`.
                let out_h = unsafe { c.0.add(i * lq * d + h * dh) };
                unsafe {
                    product(sgemm, (lq, lm, dh), scale, qh, (k.head(i, h, dh), k.row, true), 0.0, (s, lk));
                    if let Some((ek, _, e)) = &extra {
                        // A few rows: plain dot products (a BLAS call costs more).
                        for r in 0..lq {
                            let q_row = std::slice::from_raw_parts(qh.0.add(r * qh.1), dh);
                            for j in 0..*e {
                                let k_row = std::slice::from_raw_parts(ek.head(i, h, dh).add(j * ek.row), dh);
                                *s.add(r * lk + lm + j) = scale * dot(q_row, k_row);
                            }
                        }
                    }
                }
                if let Some((m, per_item)) = mask {
                    let m = &m[if per_item { i * lq * lk } else { 0 }..][..lq * lk];
                    scores.iter_mut().zip(m).for_each(|(s, m)| *s += m);
                }
                exp_rows(scores, lk, inverse_sums);
                let s = scores.as_ptr();
                // SAFETY: as above.
                unsafe {
                    product(sgemm, (lq, dh, lm), 1.0, (s, lk), (v.head(i, h, dh), v.row, false), 0.0, (out_h, d));
                    if let Some((_, ev, e)) = &extra {
                        for r in 0..lq {
                            let out_row = std::slice::from_raw_parts_mut(out_h.add(r * d), dh);
                            for j in 0..*e {
                                let w = *s.add(r * lk + lm + j);
                                let v_row = std::slice::from_raw_parts(ev.head(i, h, dh).add(j * ev.row), dh);
                                out_row.iter_mut().zip(v_row).for_each(|(o, v)| *o += w * v);
                            }
                        }
                    }
                }
                for (r, inv) in inverse_sums.iter().enumerate() {
                    // SAFETY: row `r` of this task's output block.
                    let row = unsafe { std::slice::from_raw_parts_mut(out_h.add(r * d), dh) };
                    row.iter_mut().for_each(|x| *x *= inv);
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((b, lq, d))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{composed_attention as reference, max_diff};
    use candle_core::{DType, Device};

    #[test]
    fn the_vectorised_exp_matches_the_standard_one() {
        for i in 0..=200_000 {
            let x = -90.0 * i as f32 / 200_000.0;
            let (ours, std) = (exp_nonpositive(x), x.exp());
            if x > -87.0 {
                assert!((ours - std).abs() <= 3e-7 * std, "e^{x}: {ours} vs {std}");
            } else {
                assert_eq!(ours, 0.0, "e^{x}");
            }
        }
        let mut row = vec![0.5, -1e9, 3.0, 3.0, -2.0, 0.0, 1.0, 2.0, -1.0, 4.0, 0.25];
        let want: Vec<f32> = {
            let e: Vec<f32> = row.iter().map(|&x: &f32| (x - 4.0).exp()).collect();
            let s: f32 = e.iter().sum();
            e.iter().map(|x| x / s).collect()
        };
        let inverse_sum = exp_shifted(&mut row);
        for (a, b) in row.iter().map(|x| x * inverse_sum).zip(&want) {
            assert!((a - b).abs() < 1e-6, "{row:?} vs {want:?}");
        }
    }

    #[test]
    fn equals_the_composed_path() {
        let dev = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1f32, s, &dev).unwrap();
        let (b, lq, lk, d, heads) = (2, 7, 11, 24, 3);
        let (q, k, v) = (r(&[b, lq, d]), r(&[b, lk, d]), r(&[b, lk, d]));
        if !available(&q) {
            return; // FORESIGHT_BLAS=off: the composed path runs instead.
        }
        // Masks as the policy builds them (0 or -1e9), shared or per item;
        // every row keeps its first key.
        let n = b * lq * lk;
        let hidden: Vec<f32> = (0..n).map(|i| if i % lk != 0 && (i * 7919) % 5 < 2 { -1e9 } else { 0.0 }).collect();
        let per_item = Tensor::from_vec(hidden, (b, 1, lq, lk), &dev).unwrap();
        let shared = per_item.narrow(0, 0, 1).unwrap();
        for mask in [None, Some(&shared), Some(&per_item)] {
            let want = reference(&q, &k, &v, heads, mask);
            let got = attention(&q, &k, &v, None, heads, mask).unwrap();
            assert_eq!(got.dims(), &[b, lq, d]);
            assert!(max_diff(&got, &want) < 1e-5, "mask {:?}", mask.map(|m| m.dims().to_vec()));
        }
        // Strided operands (q and k as column blocks of one packed projection) read in place.
        let qk = r(&[b, lq, 2 * d]);
        let (q2, k2) = (qk.narrow(2, 0, d).unwrap(), qk.narrow(2, d, d).unwrap());
        let v2 = r(&[b, lq, d]);
        let want = reference(&q2.contiguous().unwrap(), &k2.contiguous().unwrap(), &v2, heads, None);
        assert!(max_diff(&attention(&q2, &k2, &v2, None, heads, None).unwrap(), &want) < 1e-5);
        // Extra keys and values (one row shared by the batch, as the
        // denoising step's token) equal the concatenated ones.
        let (ek, ev) = (r(&[1, 1, d]), r(&[1, 1, d]));
        let cat = |x: &Tensor, e: &Tensor| Tensor::cat(&[x, &e.broadcast_as((b, 1, d)).unwrap()], 1).unwrap();
        let with = Tensor::cat(&[&shared, &Tensor::zeros((1, 1, lq, 1), DType::F32, &dev).unwrap()], 3).unwrap();
        for mask in [None, Some(&with)] {
            let want = reference(&q, &cat(&k, &ek), &cat(&v, &ev), heads, mask);
            let got = attention(&q, &k, &v, Some((&ek, &ev)), heads, mask).unwrap();
            assert!(max_diff(&got, &want) < 1e-5, "extra row, mask {}", mask.is_some());
        }
        // Shapes that do not fit are errors.
        assert!(attention(&q, &k, &r(&[b, lk + 1, d]), None, heads, None).is_err());
        assert!(attention(&q, &k, &v, None, 5, None).is_err());
        assert!(attention(&q, &k, &v, None, heads, Some(&r(&[1, 1, lq, lk + 1]))).is_err());
        assert!(attention(&q, &k, &v, Some((&ek, &ev)), heads, Some(&shared)).is_err());
        assert!(attention(&q, &k, &v, Some((&ek, &r(&[1, 2, d]))), heads, None).is_err());
    }
}
