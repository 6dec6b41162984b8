//! DETR's post-norm transformer layers, batch-first (`[B, L, d]`).
//! Attention weights use PyTorch's packed `in_proj_weight` (q; k; v).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::nn::{dropout, linear, softmax_last_dim, LayerNorm, Linear};
use crate::blas::{PackedWeight, RowBias};
use crate::{attention, blas};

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

impl KeyValues {
    /// Keys followed by `other`'s along the sequence (`other` may have batch 1).
    pub fn concat(&self, other: &KeyValues) -> Result<KeyValues> {
        let cat = |a: &Tensor, b: &Tensor| {
            let (batch, rows, d) = b.dims3()?;
            let b = if batch == 1 { b.broadcast_as((a.dim(0)?, rows, d))? } else { b.clone() };
            Tensor::cat(&[a, &b], 1)
        };
        Ok(KeyValues { k: cat(&self.k, &other.k)?, v: cat(&self.v, &other.v)? })
    }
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
        let out = if !train && attention::available(q) {
            attention::attention(q, &kv.k, &kv.v, extra.map(|e| (&e.k, &e.v)), self.heads, mask)?
        } else {
            let joined;
            let kv = match extra {
                Some(e) => {
                    joined = kv.concat(e)?;
                    &joined
                }
                None => kv,
            };
            let (b, l, d) = q.dims3()?;
            let split = |x: &Tensor| {
                let (b, l, d) = x.dims3()?;
                x.reshape((b, l, self.heads, d / self.heads))?.transpose(1, 2)?.contiguous()
            };
            let scale = 1.0 / ((d / self.heads) as f64).sqrt();
            let mut scores = blas::matmul(&(split(q)? * scale)?, &split(&kv.k)?.t()?)?;
            if let Some(m) = mask {
                scores = scores.broadcast_add(m)?;
            }
            let weights = dropout(&softmax_last_dim(&scores, train)?, self.dropout, train)?;
            blas::matmul(&weights, &split(&kv.v)?)?.transpose(1, 2)?.reshape((b, l, d))?
        };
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

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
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

    pub fn forward(&self, x: &Tensor, pos: &Tensor, train: bool) -> Result<Tensor> {
        let qk = x.broadcast_add(pos)?;
        let a = self.self_attn.self_attend(&qk, x, None, train)?;
        let x = self.norm1.forward(&(x + dropout(&a, self.dropout, train)?)?, train)?;
        let f = self.ff.forward(&x, train)?;
        self.norm2.forward(&(&x + dropout(&f, self.dropout, train)?)?, train)
    }
}

/// `TransformerDecoderLayer` (post-norm): masked self-attention with the
/// query positions on q and k, cross-attention to the memory (positions on
/// its keys), feed-forward.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    self_attn: MultiHeadAttention,
    pub cross_attn: MultiHeadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f64,
    frozen: Option<FrozenDecoderLayer>,
}

/// What inference computes once for a layer whose weights no longer change
/// ([`DecoderLayer::freeze`]): the weights packed for [`PackedWeight`], and
/// the query positions' share of the projections, since
/// `(tgt + pos)·Wᵀ + b = tgt·Wᵀ + (pos·Wᵀ + b)`.
#[derive(Debug, Clone)]
struct FrozenDecoderLayer {
    /// q; k; v of the self-attention, in one product.
    in_proj: PackedWeight,
    self_out: PackedWeight,
    cross_q: PackedWeight,
    cross_out: PackedWeight,
    linear1: PackedWeight,
    linear2: PackedWeight,
    /// Per query set: the self-attention's `[L, 3d]` bias (positions on q
    /// and k, none on v) and the cross-attention query's `[L, d]`.
    positions: Vec<(Tensor, Tensor)>,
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
            frozen: None,
        })
    }

    /// Prepares the inference path for queries at each of `query_sets`
    /// (`[L, d]` positions, told apart by their length L). Nothing changes
    /// where [`PackedWeight`] cannot run. The weights must not change after.
    pub fn freeze(&mut self, query_sets: &[Tensor]) -> Result<()> {
        let (sa, ca) = (&self.self_attn, &self.cross_attn);
        let d = sa.d();
        let pack = |w: &Tensor| PackedWeight::new(w);
        let (Some(in_proj), Some(self_out), Some(cross_q), Some(cross_out), Some(linear1), Some(linear2)) = (
            pack(&Tensor::cat(&[&sa.wqk, &sa.wv], 0)?)?,
            pack(sa.out_proj.weight())?,
            pack(&ca.wqk.narrow(0, 0, d)?)?,
            pack(ca.out_proj.weight())?,
            pack(self.ff.linear1.weight())?,
            pack(self.ff.linear2.weight())?,
        ) else {
            return Ok(());
        };
        let mut positions = Vec::with_capacity(query_sets.len());
        for pos in query_sets {
            let l = pos.dim(0)?;
            let qk = blas::linear(pos, &sa.wqk, Some(&sa.bqk))?;
            let v = sa.bv.unsqueeze(0)?.broadcast_as((l, d))?;
            let cross = MultiHeadAttention::project(pos, &ca.wqk, &ca.bqk, 0..d)?;
            positions.push((Tensor::cat(&[&qk, &v], 1)?.contiguous()?, cross.contiguous()?));
        }
        self.frozen = Some(FrozenDecoderLayer { in_proj, self_out, cross_q, cross_out, linear1, linear2, positions });
        Ok(())
    }

    /// The frozen layer's pass for `tgt` `[B, L, d]`, if it was frozen for L queries.
    fn forward_frozen(
        &self,
        tgt: &Tensor,
        memory: &KeyValues,
        step: &KeyValues,
        mask: Option<&Tensor>,
    ) -> Result<Option<Tensor>> {
        let Some(f) = &self.frozen else { return Ok(None) };
        let l = tgt.dim(1)?;
        let Some((self_bias, cross_bias)) = f.positions.iter().find(|(b, _)| b.dim(0).is_ok_and(|n| n == l)) else {
            return Ok(None);
        };
        if !attention::available(tgt) {
            return Ok(None);
        }
        let (d, heads) = (self.self_attn.d(), self.self_attn.heads);
        fn vector(l: &Linear) -> RowBias<'_> {
            RowBias::Vector(l.bias())
        }
        let qkv = f.in_proj.forward(tgt, RowBias::PerPosition(self_bias), false)?;
        let (q, k, v) = (qkv.narrow(2, 0, d)?, qkv.narrow(2, d, d)?, qkv.narrow(2, 2 * d, d)?);
        let a = attention::attention(&q, &k, &v, None, heads, mask)?;
        let a = f.self_out.forward(&a, vector(&self.self_attn.out_proj), false)?;
        let tgt = self.norm1.forward(&(tgt + a)?, false)?;
        let q = f.cross_q.forward(&tgt, RowBias::PerPosition(cross_bias), false)?;
        let c = attention::attention(&q, &memory.k, &memory.v, Some((&step.k, &step.v)), heads, None)?;
        let c = f.cross_out.forward(&c, vector(&self.cross_attn.out_proj), false)?;
        let tgt = self.norm2.forward(&(&tgt + c)?, false)?;
        let h = f.linear1.forward(&tgt, vector(&self.ff.linear1), true)?;
        let y = f.linear2.forward(&h, vector(&self.ff.linear2), false)?;
        Ok(Some(self.norm3.forward(&(&tgt + y)?, false)?))
    }

    /// `memory`: the observation's cross-attention keys and values, then
    /// `step`'s (the diffusion-step token).
    pub fn forward(
        &self,
        tgt: &Tensor,
        query_pos: &Tensor,
        memory: &KeyValues,
        step: &KeyValues,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        if !train {
            if let Some(out) = self.forward_frozen(tgt, memory, step, mask)? {
                return Ok(out);
            }
        }
        let qk = tgt.broadcast_add(query_pos)?;
        let a = self.self_attn.self_attend(&qk, tgt, mask, train)?;
        let tgt = self.norm1.forward(&(tgt + dropout(&a, self.dropout, train)?)?, train)?;
        let c = self.cross_attn.attend(&tgt.broadcast_add(query_pos)?, memory, Some(step), None, train)?;
        let tgt = self.norm2.forward(&(&tgt + dropout(&c, self.dropout, train)?)?, train)?;
        let f = self.ff.forward(&tgt, train)?;
        self.norm3.forward(&(&tgt + dropout(&f, self.dropout, train)?)?, train)
    }
}
