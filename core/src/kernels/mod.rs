//! The CPU kernels the policy and the tokenizer run on, and the one place
//! that decides, call by call, whether a fused kernel or candle's composed
//! ops compute a result. Layers call the functions here and never ask.
//!
//! A fused kernel runs where its inputs are f32 on the CPU (with a BLAS
//! library, for the ones that multiply). The inference kernels (attention,
//! the packed products, the residual norm) have no backward pass, so they
//! run only where no input tracks its op graph ([`Tensor::track_op`]); the
//! norms, the softmax, dropout, the convolution and the products have
//! backward passes of their own and run in training too. Elsewhere candle's
//! composed ops run, with their gradients. The measurements behind each
//! kernel are in its module's docs.

mod add_relu;
pub mod attention;
mod attention_train;
pub mod blas;
pub mod conv;
mod dropout;
mod frame_norm;
mod layer_norm;
mod max_pool;
mod softmax;

use candle_core::{CpuStorage, Layout, Result, Tensor};

pub use add_relu::{add_relu, where_positive};
pub use blas::{backend, linear, linear_relu, matmul, with_bias, Bias, PackedWeight, Precision, RowBias};
pub use conv::conv2d;
pub use dropout::{dropout, with_dropout_seed};
pub use frame_norm::{frame_norm, group_norm};
pub use layer_norm::{layer_norm, residual_layer_norm};
pub use max_pool::max_pool_3x3_stride_2;
pub use softmax::softmax_last_dim;

/// A contiguous f32 operand's values, for the ops' CPU passes; `op` names
/// the op in the error.
pub(crate) fn values<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{op}: an operand is not contiguous") };
    Ok(&s.as_slice::<f32>()?[start..end])
}

/// Whether no gradient flows through any of `ts`.
pub(crate) fn gradient_free(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| !t.track_op())
}

/// Multi-head attention: `softmax(q·kᵀ / √d_head + mask) · v` per head, with
/// `dropout` on the weights. `q` `[B, Lq, d]`; `k`, `v` `[B, Lk, d]`;
/// `extra`: keys and values `[B|1, E, d]` that follow `k` and `v`; `mask`
/// additive, `[B|1, 1, Lq, Lk + E]` or `[Lq, Lk + E]`. Returns `[B, Lq, d]`,
/// the heads side by side. One pass per head where no gradient and no
/// dropout are wanted ([`attention::attention`]); one pass per head forward
/// and one backward in training (`attention_train`); candle's ops without
/// a BLAS library.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    extra: Option<(&Tensor, &Tensor)>,
    heads: usize,
    mask: Option<&Tensor>,
    dropout_p: f64,
) -> Result<Tensor> {
    let mut inputs = vec![q, k, v];
    if let Some((ek, ev)) = extra {
        inputs.extend([ek, ev]);
    }
    if dropout_p == 0.0 && gradient_free(&inputs) && attention::available(q) {
        return attention::attention(q, k, v, extra, heads, mask);
    }
    let (k, v) = match extra {
        None => (k.clone(), v.clone()),
        Some((ek, ev)) => {
            // `extra` may have batch 1: it is broadcast to `k`'s.
            let cat = |a: &Tensor, e: &Tensor| {
                let (batch, rows, d) = e.dims3()?;
                let e = if batch == 1 { e.broadcast_as((a.dim(0)?, rows, d))? } else { e.clone() };
                Tensor::cat(&[a, &e], 1)
            };
            (cat(k, ek)?, cat(v, ev)?)
        }
    };
    if attention::available(q) {
        return attention_train::attention(q, &k, &v, heads, mask, dropout_p);
    }
    let (b, l, d) = q.dims3()?;
    let split = |x: &Tensor| {
        let (b, l, d) = x.dims3()?;
        x.reshape((b, l, heads, d / heads))?.transpose(1, 2)?.contiguous()
    };
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let mut scores = matmul(&(split(q)? * scale)?, &split(&k)?.t()?)?;
    if let Some(m) = mask {
        scores = scores.broadcast_add(m)?;
    }
    let weights = dropout(&softmax_last_dim(&scores)?, dropout_p)?;
    matmul(&weights, &split(&v)?)?.transpose(1, 2)?.reshape((b, l, d))
}
