//! DETR's post-norm transformer layers, batch-first (`[B, L, d]`).
//! Attention weights use PyTorch's packed `in_proj_weight` (q; k; v).

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::nn::{dropout, linear, LayerNorm, Linear};
use crate::kernels::{self, blas};

mod frozen;
pub use frozen::{FrozenDecoderLayer, FrozenEncoderLayer};

#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    /// q and k stacked (`[2d, d]`): self-attention projects both from one input.
    wqk: Tensor,
    bqk: Tensor,
    wv: Tensor,
    bv: Tensor,
    out_proj: Linear,
    heads: usize,
    dropout: f64,
}

/// Projected keys and values, `[B, L, d]` (heads side by side).
#[derive(Debug, Clone)]
pub struct KeyValues {
    pub k: Tensor,
    pub v: Tensor,
}

impl MultiHeadAttention {
    pub fn new(d: usize, heads: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        let bound = (6.0 / (2 * d) as f64).sqrt();
        let w = vb.get_with_hints((3 * d, d), "in_proj_weight", Init::Uniform { lo: -bound, up: bound })?;
        let b = vb.get_with_hints(3 * d, "in_proj_bias", Init::Const(0.0))?;
        let out_proj = linear(d, d, vb.pp("out_proj"))?;
        Ok(Self {
            wqk: w.narrow(0, 0, 2 * d)?,
            bqk: b.narrow(0, 0, 2 * d)?,
            wv: w.narrow(0, 2 * d, d)?,
            bv: b.narrow(0, 2 * d, d)?,
            out_proj,
            heads,
            dropout,
        })
    }

    fn d(&self) -> usize {
        self.wv.dim(0).expect("a matrix")
    }

    fn project(x: &Tensor, w: &Tensor, b: &Tensor, rows: std::ops::Range<usize>) -> Result<Tensor> {
        let n = rows.len();
        blas::linear(x, &w.narrow(0, rows.start, n)?, Some(&b.narrow(0, rows.start, n)?))
    }

    /// Keys from `key` (positions already added) and values from `value`.
    pub fn key_values(&self, key: &Tensor, value: &Tensor) -> Result<KeyValues> {
        let d = self.d();
        Ok(KeyValues {
            k: Self::project(key, &self.wqk, &self.bqk, d..2 * d)?,
            v: Self::project(value, &self.wv, &self.bv, 0..d)?,
        })
    }

    /// Attention of `query` over `kv` and then `extra` (fewer rows, read in
    /// place); `mask` is additive, `[B|1, 1, Q, K]`.
    pub fn attend(
        &self,
        query: &Tensor,
        kv: &KeyValues,
        extra: Option<&KeyValues>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let q = Self::project(query, &self.wqk, &self.bqk, 0..self.d())?;
        self.combine(&q, kv, extra, mask, train)
    }

    /// Self-attention: q and k from `qk` in one product, v from `value`.
    pub fn self_attend(&self, qk: &Tensor, value: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let d = self.d();
        let both = blas::linear(qk, &self.wqk, Some(&self.bqk))?;
        let kv = KeyValues { k: both.narrow(2, d, d)?, v: Self::project(value, &self.wv, &self.bv, 0..d)? };
        self.combine(&both.narrow(2, 0, d)?, &kv, None, mask, train)
    }

    /// The heads' attention of projected `q` over `kv`, then the output projection.
    fn combine(
        &self,
        q: &Tensor,
        kv: &KeyValues,
        extra: Option<&KeyValues>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let dropout_p = if train { self.dropout } else { 0.0 };
        let out = kernels::attention(q, &kv.k, &kv.v, extra.map(|e| (&e.k, &e.v)), self.heads, mask, dropout_p)?;
        self.out_proj.forward(&out)
    }
}

#[derive(Debug, Clone)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    dropout: f64,
}

impl FeedForward {
    fn new(d: usize, ff: usize, dropout: f64, vb: &VarBuilder) -> Result<Self> {
        Ok(Self { linear1: linear(d, ff, vb.pp("linear1"))?, linear2: linear(ff, d, vb.pp("linear2"))?, dropout })
    }
}

impl ModuleT for FeedForward {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = dropout(&self.linear1.forward_relu(x)?, self.dropout, train)?;
        self.linear2.forward(&h)
    }
}

/// `TransformerEncoderLayer` (post-norm): q = k = x + pos, v = x.
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    self_attn: MultiHeadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: f64,
}

impl EncoderLayer {
    pub fn new(d: usize, heads: usize, ff: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiHeadAttention::new(d, heads, dropout, vb.pp("self_attn"))?,
            ff: FeedForward::new(d, ff, dropout, &vb)?,
            norm1: LayerNorm::new(d, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d, vb.pp("norm2"))?,
            dropout,
        })
    }

    /// `x` `[B, L, d]` at positions `pos` `[1|B, L, d]`; dropout when `train`.
    pub fn forward_t(&self, x: &Tensor, pos: &Tensor, train: bool) -> Result<Tensor> {
        let qk = x.broadcast_add(pos)?;
        let a = self.self_attn.self_attend(&qk, x, None, train)?;
        let x = self.norm1.forward(&(x + dropout(&a, self.dropout, train)?)?)?;
        let f = self.ff.forward_t(&x, train)?;
        self.norm2.forward(&(&x + dropout(&f, self.dropout, train)?)?)
    }
}

/// `TransformerDecoderLayer` (post-norm): masked self-attention with the
/// query positions on q and k, cross-attention to the memory (positions on
/// its keys), feed-forward.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    self_attn: MultiHeadAttention,
    cross_attn: MultiHeadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f64,
}

impl DecoderLayer {
    pub fn new(d: usize, heads: usize, ff: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiHeadAttention::new(d, heads, dropout, vb.pp("self_attn"))?,
            cross_attn: MultiHeadAttention::new(d, heads, dropout, vb.pp("multihead_attn"))?,
            ff: FeedForward::new(d, ff, dropout, &vb)?,
            norm1: LayerNorm::new(d, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d, vb.pp("norm2"))?,
            norm3: LayerNorm::new(d, vb.pp("norm3"))?,
            dropout,
        })
    }

    /// The cross-attention keys and values of `memory` `[B, L, d]`;
    /// `with_pos` is `memory` plus its positions.
    pub fn memory_key_values(&self, memory: &Tensor, with_pos: &Tensor) -> Result<KeyValues> {
        self.cross_attn.key_values(with_pos, memory)
    }

    /// The diffusion-step token's: `time` as its value, `time_key` (with its position) as its key.
    pub fn step_key_values(&self, time: &Tensor, time_key: &Tensor) -> Result<KeyValues> {
        self.cross_attn.key_values(time_key, time)
    }

    /// `memory`: the observation's cross-attention keys and values, then
    /// `step`'s (the diffusion-step token); dropout when `train`.
    pub fn forward_t(
        &self,
        tgt: &Tensor,
        query_pos: &Tensor,
        memory: &KeyValues,
        step: &KeyValues,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let qk = tgt.broadcast_add(query_pos)?;
        let a = self.self_attn.self_attend(&qk, tgt, mask, train)?;
        let tgt = self.norm1.forward(&(tgt + dropout(&a, self.dropout, train)?)?)?;
        let c = self.cross_attn.attend(&tgt.broadcast_add(query_pos)?, memory, Some(step), None, train)?;
        let tgt = self.norm2.forward(&(&tgt + dropout(&c, self.dropout, train)?)?)?;
        let f = self.ff.forward_t(&tgt, train)?;
        self.norm3.forward(&(&tgt + dropout(&f, self.dropout, train)?)?)
    }
}
