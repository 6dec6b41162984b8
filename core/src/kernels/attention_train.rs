//! Multi-head attention with its gradient, for training on the CPU.
//!
//! Per batch item and head: `P = softmax(scale · q·kᵀ + mask)`, dropout on
//! `P`, `out = P_d · v`, with q, k and v read as column blocks of their
//! `[B, L, d]` rows. The backward pass computes the scores again (they are
//! small next to what the composed path keeps) and makes the dropout mask
//! again from its seed. The composed path splits and merges the heads with
//! copies and makes about ten tensors forward and twenty backward.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::attention::{exp_shifted, mask_blocks};
use super::blas::{self, OutPtr, NO_TRANS, ROW_MAJOR, TRANS};
use super::dropout::Dropout;
use super::values;

/// `q` `[B, Lq, d]`, `k` and `v` `[B, Lk, d]`, `mask` additive `[B|1, 1, Lq,
/// Lk]` or `[Lq, Lk]`, dropout `p` on the weights. The caller has checked
/// that a BLAS library is open and the tensors are f32 on the CPU.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, mask: Option<&Tensor>, p: f64) -> Result<Tensor> {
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
    // Detached: the mask is a constant of the op, not one of its inputs.
    let mask = mask.map(|m| mask_blocks(m, b, lq, lk).map(|(m, per_item)| (m.detach(), per_item))).transpose()?;
    let op = TrainedAttention { heads, mask, dropout: (p > 0.0).then(|| Dropout::new(p)) };
    q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}

struct TrainedAttention {
    heads: usize,
    /// The contiguous mask, and whether it has one entry per batch item.
    mask: Option<(Tensor, bool)>,
    dropout: Option<Dropout>,
}

/// Sizes of one call: query and key rows, width, head width.
#[derive(Clone, Copy)]
struct Dims {
    lq: usize,
    lk: usize,
    d: usize,
    dh: usize,
}

/// Row-major `c = alpha · op(a) · op(b) + beta · c` for `(m, n, k)`, each
/// operand a pointer, its leading dimension and whether it is transposed.
///
/// # Safety
/// The blocks must lie inside their buffers, and no other thread may write
/// `c`'s block.
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    sgemm: blas::Sgemm,
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    a: (*const f32, usize, bool),
    b: (*const f32, usize, bool),
    beta: f32,
    c: (*mut f32, usize),
) {
    let t = |x: bool| if x { TRANS } else { NO_TRANS };
    let i = |x: usize| x as i32;
    sgemm(ROW_MAJOR, t(a.2), t(b.2), i(m), i(n), i(k), alpha, a.0, i(a.1), b.0, i(b.1), beta, c.0, i(c.1));
}

impl TrainedAttention {
    /// The mask's values, and whether it has one block per batch item.
    fn with_mask<T>(&self, f: impl FnOnce(Option<(&[f32], bool)>) -> Result<T>) -> Result<T> {
        let Some((m, per_item)) = &self.mask else { return f(None) };
        let (storage, layout) = m.storage_and_layout();
        let Storage::Cpu(s) = &*storage else { candle_core::bail!("attention: the mask is not on the CPU") };
        f(Some((values(s, layout, "attention")?, *per_item)))
    }

    /// Task `(i, h)`'s weights into `weights` (`Lq × Lk`): the softmax of
    /// its scores, and with dropout, `kept` as the weights after the mask.
    fn weights(
        &self,
        dims: Dims,
        task: usize,
        qk: (&[f32], &[f32]),
        mask: Option<(&[f32], bool)>,
        weights: &mut [f32],
        kept: &mut [f32],
    ) {
        let Dims { lq, lk, d, dh } = dims;
        let (i, h) = (task / self.heads, task % self.heads);
        let sgemm = blas::sgemm().expect("checked by the caller");
        let scale = 1.0 / (dh as f32).sqrt();
        let (q, k) = (qk.0[i * lq * d + h * dh..].as_ptr(), qk.1[i * lk * d + h * dh..].as_ptr());
        // SAFETY: the head's blocks lie inside q and k; `weights` is this task's own.
        unsafe { product(sgemm, (lq, lk, dh), scale, (q, d, false), (k, d, true), 0.0, (weights.as_mut_ptr(), lk)) };
        if let Some((m, per_item)) = mask {
            let m = &m[if per_item { i * lq * lk } else { 0 }..][..lq * lk];
            weights.iter_mut().zip(m).for_each(|(s, m)| *s += m);
        }
        for row in weights.chunks_exact_mut(lk) {
            let inv = exp_shifted(row);
            row.iter_mut().for_each(|w| *w *= inv);
        }
        if let Some(drop) = &self.dropout {
            let first = (task * lq * lk) as u64;
            for (j, (o, &w)) in kept.iter_mut().zip(weights.iter()).enumerate() {
                *o = drop.scaled(first + j as u64, w);
            }
        }
    }
}

impl CustomOp3 for TrainedAttention {
    fn name(&self) -> &'static str {
        "trained-attention"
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
        let (b, lq, d) = l1.shape().dims3()?;
        let lk = l2.dims()[1];
        let dims = Dims { lq, lk, d, dh: d / self.heads };
        let (q, k, v) = (values(s1, l1, "attention")?, values(s2, l2, "attention")?, values(s3, l3, "attention")?);
        let sgemm = blas::sgemm().expect("checked by the caller");
        let mut out = vec![0f32; b * lq * d];
        let o = OutPtr(out.as_mut_ptr());
        self.with_mask(|mask| {
            (0..b * self.heads).into_par_iter().for_each_init(
                || (vec![0f32; lq * lk], vec![0f32; if self.dropout.is_some() { lq * lk } else { 0 }]),
                |(weights, kept), task| {
                    let o = &o;
                    self.weights(dims, task, (q, k), mask, weights, kept);
                    let p = if self.dropout.is_some() { &kept[..] } else { &weights[..] };
                    let (i, h) = (task / self.heads, task % self.heads);
                    let v_h = v[i * lk * d + h * dims.dh..].as_ptr();
                    // SAFETY: each task writes only its own head's columns of item `i`.
                    unsafe {
                        let out_h = o.0.add(i * lq * d + h * dims.dh);
                        product(
                            sgemm,
                            (lq, dims.dh, lk),
                            1.0,
                            (p.as_ptr(), lk, false),
                            (v_h, d, false),
                            0.0,
                            (out_h, d),
                        );
                    }
                },
            );
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), Shape::from((b, lq, d))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = AttentionGrad {
            forward: TrainedAttention { heads: self.heads, mask: self.mask.clone(), dropout: self.dropout.clone() },
            grad: grad.contiguous()?,
        };
        let all = q.apply_op3_no_bwd(k, v, &op)?;
        let (nq, nk) = (q.elem_count(), k.elem_count());
        let dq = all.narrow(0, 0, nq)?.reshape(q.dims())?;
        let dk = all.narrow(0, nq, nk)?.reshape(k.dims())?;
        let dv = all.narrow(0, nq + nk, nk)?.reshape(v.dims())?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

/// The gradients of [`TrainedAttention`] given the output's, flat
/// `[dq, dk, dv]`. With `P` the weights, `P_d` after dropout and `dO` a
/// head's output gradient: `dv = P_dᵀ·dO`; `dP = (dO·vᵀ) ∘ mask/(1-p)`;
/// `dS = P ∘ (dP − rowsum(dP ∘ P))`; `dq = scale · dS·k`; `dk = scale · dSᵀ·q`.
struct AttentionGrad {
    forward: TrainedAttention,
    grad: Tensor,
}

impl CustomOp3 for AttentionGrad {
    fn name(&self) -> &'static str {
        "trained-attention-grad"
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
        let heads = self.forward.heads;
        let (b, lq, d) = l1.shape().dims3()?;
        let lk = l2.dims()[1];
        let dims = Dims { lq, lk, d, dh: d / heads };
        let dh = dims.dh;
        let (q, k, v) = (values(s1, l1, "attention")?, values(s2, l2, "attention")?, values(s3, l3, "attention")?);
        let (gs, gl) = self.grad.storage_and_layout();
        let Storage::Cpu(gs) = &*gs else { candle_core::bail!("attention: the gradient is not on the CPU") };
        let g = values(gs, gl, "attention")?;
        if g.len() != q.len() {
            candle_core::bail!("attention: a gradient of {} values for an output of {}", g.len(), q.len());
        }
        let sgemm = blas::sgemm().expect("checked by the caller");
        let scale = 1.0 / (dh as f32).sqrt();
        let (nq, nk) = (q.len(), k.len());
        let mut out = vec![0f32; nq + 2 * nk];
        let o = OutPtr(out.as_mut_ptr());
        let dropout = self.forward.dropout.as_ref();
        self.forward.with_mask(|mask| {
            (0..b * heads).into_par_iter().for_each_init(
                || (vec![0f32; lq * lk], vec![0f32; lq * lk], vec![0f32; if dropout.is_some() { lq * lk } else { 0 }]),
                |(weights, dp, kept), task| {
                    let o = &o;
                    self.forward.weights(dims, task, (q, k), mask, weights, kept);
                    let (i, h) = (task / heads, task % heads);
                    let (qo, ko) = (i * lq * d + h * dh, i * lk * d + h * dh);
                    let pd = if dropout.is_some() { &kept[..] } else { &weights[..] };
                    // SAFETY: the head's blocks lie inside the operands; each
                    // task writes only its own head's columns of item `i` in
                    // dq, dk and dv, and its own scratch.
                    unsafe {
                        let (dq, dk, dv) = (o.0.add(qo), o.0.add(nq + ko), o.0.add(nq + nk + ko));
                        let g_h = g[qo..].as_ptr();
                        product(sgemm, (lk, dh, lq), 1.0, (pd.as_ptr(), lk, true), (g_h, d, false), 0.0, (dv, d));
                        let dp_ptr = dp.as_mut_ptr();
                        product(
                            sgemm,
                            (lq, lk, dh),
                            1.0,
                            (g_h, d, false),
                            (v[ko..].as_ptr(), d, true),
                            0.0,
                            (dp_ptr, lk),
                        );
                        if let Some(drop) = dropout {
                            let first = (task * lq * lk) as u64;
                            for (j, x) in dp.iter_mut().enumerate() {
                                *x = drop.scaled(first + j as u64, *x);
                            }
                        }
                        // dS, in place of dP.
                        for (ds, p) in dp.chunks_exact_mut(lk).zip(weights.chunks_exact(lk)) {
                            let dot = super::attention::dot(ds, p);
                            ds.iter_mut().zip(p).for_each(|(x, &p)| *x = p * (*x - dot));
                        }
                        let ds = dp.as_ptr();
                        product(
                            sgemm,
                            (lq, dh, lk),
                            scale,
                            (ds, lk, false),
                            (k[ko..].as_ptr(), d, false),
                            0.0,
                            (dq, d),
                        );
                        product(sgemm, (lk, dh, lq), scale, (ds, lk, true), (q[qo..].as_ptr(), d, false), 0.0, (dk, d));
                    }
                },
            );
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), Shape::from(nq + 2 * nk)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_same, composed_attention as composed, max_diff};
    use candle_core::{Device, Var};

    /// The op runs on OpenBLAS only; without it these tests fail and say so.
    fn require_blas() {
        if !blas::on_blas(&[&Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap()]) {
            panic!("these tests need OpenBLAS (libopenblas0-pthread), as the kernels do");
        }
    }

    #[test]
    fn trained_attention_and_its_gradients_match_the_composed_ops() {
        require_blas();
        let dev = Device::Cpu;
        let var =
            |shape: (usize, usize, usize)| Var::from_tensor(&Tensor::randn(0f32, 1f32, shape, &dev).unwrap()).unwrap();
        let (q, k, v) = (var((2, 7, 12)), var((2, 9, 12)), var((2, 9, 12)));
        let causal: Vec<f32> = (0..7 * 9).map(|i| if i % 9 > i / 9 + 2 { f32::NEG_INFINITY } else { 0.0 }).collect();
        let causal = Tensor::from_vec(causal, (7, 9), &dev).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (2, 7, 12), &dev).unwrap();
        for mask in [None, Some(&causal)] {
            let (qt, kt, vt) = (q.as_tensor(), k.as_tensor(), v.as_tensor());
            let ours = attention(qt, kt, vt, 3, mask, 0.0).unwrap();
            let theirs = composed(qt, kt, vt, 3, mask);
            assert_same(&ours, &theirs, &probe, &[&q, &k, &v], &format!("mask {}", mask.is_some()));
        }
    }

    #[test]
    fn with_dropout_the_gradients_are_those_of_the_same_kept_weights() {
        require_blas();
        let dev = Device::Cpu;
        let var =
            |shape: (usize, usize, usize)| Var::from_tensor(&Tensor::randn(0f32, 1f32, shape, &dev).unwrap()).unwrap();
        let (q, k, v) = (var((2, 6, 8)), var((2, 5, 8)), var((2, 5, 8)));
        // One seed for every call: the same weights are dropped each time.
        let op = || TrainedAttention { heads: 2, mask: None, dropout: Some(Dropout { seed: 7, ..Dropout::new(0.3) }) };
        let run = |q: &Tensor, k: &Tensor, v: &Tensor| q.apply_op3(k, v, op()).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (2, 6, 8), &dev).unwrap();
        let loss = |out: &Tensor| (out * &probe).unwrap().sum_all().unwrap();
        let out = run(q.as_tensor(), k.as_tensor(), v.as_tensor());
        let without = attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), 2, None, 0.0).unwrap();
        assert!(max_diff(&out, &without) > 1e-3, "dropout changed nothing");
        let grads = loss(&out).backward().unwrap();
        // Each gradient against central differences along a random direction.
        let eps = 1e-2;
        for (which, x) in [("q", &q), ("k", &k), ("v", &v)] {
            let dir = Tensor::randn(0f32, 1f32, x.dims(), &dev).unwrap();
            let moved = |sign: f64| {
                let m = (x.as_tensor().detach() + (&dir * (sign * eps)).unwrap()).unwrap();
                let (qm, km, vm) = match which {
                    "q" => (m, k.as_tensor().detach(), v.as_tensor().detach()),
                    "k" => (q.as_tensor().detach(), m, v.as_tensor().detach()),
                    _ => (q.as_tensor().detach(), k.as_tensor().detach(), m),
                };
                loss(&run(&qm, &km, &vm)).to_scalar::<f32>().unwrap() as f64
            };
            let numeric = (moved(1.0) - moved(-1.0)) / (2.0 * eps);
            let g = grads.get(x.as_tensor()).unwrap();
            let analytic = (g * &dir).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
            assert!((numeric - analytic).abs() < 1e-2 * analytic.abs().max(1.0), "{which}: {numeric} vs {analytic}");
        }
    }
}
