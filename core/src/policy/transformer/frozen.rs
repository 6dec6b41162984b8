//! The transformer layers for inference, once their weights no longer
//! change ([`EncoderLayer::freeze`], [`DecoderLayer::freeze`]).
//!
//! Each weight is packed once for [`PackedWeight`], and the positions'
//! share of every projection is computed once per position set, since
//! `(x + pos)·Wᵀ + b = x·Wᵀ + (pos·Wᵀ + b)`: q, k and v of a self-attention
//! then come from one product with a per-position bias. Position sets are
//! told apart by their length (the action queries alone; with the video
//! queries; the memory).
//!
//! The packed products run in the [`Precision`] a layer is frozen in; the
//! attention itself, the norms and the position biases stay f32.

use candle_core::{Result, Tensor};

use super::{DecoderLayer, EncoderLayer, FeedForward, KeyValues, MultiHeadAttention};
use crate::kernels::{self, blas, PackedWeight, Precision, RowBias};
use crate::policy::nn::Linear;

fn vector(l: &Linear) -> RowBias<'_> {
    RowBias::Vector(l.bias())
}

/// The bias for `l` positions, if one was made.
fn for_length(biases: &[Tensor], l: usize) -> Option<&Tensor> {
    biases.iter().find(|b| b.dim(0).is_ok_and(|n| n == l))
}

/// An encoder layer for inference.
#[derive(Debug, Clone)]
pub enum FrozenEncoderLayer {
    /// Packed weights for the CPU kernels, for inputs at one position set.
    Packed { layer: EncoderLayer, self_attn: PackedSelfAttention, ff: PackedFeedForward },
    /// Where they cannot run (another device or dtype): the trained layer without dropout.
    Eval(EncoderLayer),
}

impl EncoderLayer {
    /// The layer for inputs at positions `pos` `[L, d]`, its products in `precision`.
    pub fn freeze(self, pos: &Tensor, precision: Precision) -> Result<FrozenEncoderLayer> {
        let self_attn = PackedSelfAttention::new(&self.self_attn, std::slice::from_ref(pos), precision)?;
        Ok(match (self_attn, PackedFeedForward::new(&self.ff, precision)?) {
            (Some(self_attn), Some(ff)) => FrozenEncoderLayer::Packed { layer: self, self_attn, ff },
            _ => FrozenEncoderLayer::Eval(self),
        })
    }
}

impl FrozenEncoderLayer {
    /// `x` `[B, L, d]` at positions `pos` `[1, L, d]` (those it was frozen for).
    pub fn forward(&self, x: &Tensor, pos: &Tensor) -> Result<Tensor> {
        match self {
            Self::Packed { layer, self_attn, ff } => {
                let x = layer.norm1.forward_residual(x, &self_attn.forward(&layer.self_attn, x, None)?)?;
                layer.norm2.forward_residual(&x, &ff.forward(&layer.ff, &x)?)
            }
            Self::Eval(layer) => layer.forward_t(x, pos, false),
        }
    }
}

/// A decoder layer for inference.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant, reason = "a few layers per model, made once")]
pub enum FrozenDecoderLayer {
    /// Packed weights for the CPU kernels, for queries at each of the query
    /// position sets and a memory at each of the memory position sets.
    Packed {
        layer: DecoderLayer,
        self_attn: PackedSelfAttention,
        cross_attn: PackedCrossAttention,
        ff: PackedFeedForward,
    },
    /// Where they cannot run (another device or dtype): the trained layer without dropout.
    Eval(DecoderLayer),
}

impl DecoderLayer {
    /// The layer for queries at each of `query_sets` and a memory at each of
    /// `memory_sets` (`[L, d]` positions, told apart by their length L),
    /// its products in `precision`.
    pub fn freeze(
        self,
        query_sets: &[Tensor],
        memory_sets: &[Tensor],
        precision: Precision,
    ) -> Result<FrozenDecoderLayer> {
        let parts = (
            PackedSelfAttention::new(&self.self_attn, query_sets, precision)?,
            PackedCrossAttention::new(&self.cross_attn, query_sets, memory_sets, precision)?,
            PackedFeedForward::new(&self.ff, precision)?,
        );
        Ok(match parts {
            (Some(self_attn), Some(cross_attn), Some(ff)) => {
                FrozenDecoderLayer::Packed { layer: self, self_attn, cross_attn, ff }
            }
            _ => FrozenDecoderLayer::Eval(self),
        })
    }
}

impl FrozenDecoderLayer {
    fn layer(&self) -> &DecoderLayer {
        match self {
            Self::Packed { layer, .. } | Self::Eval(layer) => layer,
        }
    }

    /// See [`DecoderLayer::memory_key_values`].
    pub fn memory_key_values(&self, memory: &Tensor, with_pos: &Tensor) -> Result<KeyValues> {
        match self {
            Self::Packed { layer, cross_attn, .. } => cross_attn.memory(&layer.cross_attn, memory),
            Self::Eval(layer) => layer.memory_key_values(memory, with_pos),
        }
    }

    /// See [`DecoderLayer::step_key_values`].
    pub fn step_key_values(&self, time: &Tensor, time_key: &Tensor) -> Result<KeyValues> {
        self.layer().step_key_values(time, time_key)
    }

    /// See [`DecoderLayer::forward_t`]; `tgt` `[B, L, d]` with L one of the query sets' lengths.
    pub fn forward(
        &self,
        tgt: &Tensor,
        query_pos: &Tensor,
        memory: &KeyValues,
        step: &KeyValues,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let Self::Packed { layer, self_attn, cross_attn, ff } = self else {
            return self.layer().forward_t(tgt, query_pos, memory, step, mask, false);
        };
        let a = self_attn.forward(&layer.self_attn, tgt, mask)?;
        let tgt = layer.norm1.forward_residual(tgt, &a)?;
        let c = cross_attn.forward(&layer.cross_attn, &tgt, memory, step)?;
        let tgt = layer.norm2.forward_residual(&tgt, &c)?;
        let y = ff.forward(&layer.ff, &tgt)?;
        layer.norm3.forward_residual(&tgt, &y)
    }
}

/// Self-attention with positions on q and k (none on v), then the output
/// projection.
#[derive(Debug, Clone)]
pub struct PackedSelfAttention {
    in_proj: PackedWeight,
    out_proj: PackedWeight,
    /// Per position set, `[L, 3d]`.
    biases: Vec<Tensor>,
}

impl PackedSelfAttention {
    fn new(a: &MultiHeadAttention, position_sets: &[Tensor], precision: Precision) -> Result<Option<Self>> {
        let d = a.d();
        let pack = |w: &Tensor| PackedWeight::with_precision(w, precision);
        let (Some(in_proj), Some(out_proj)) = (pack(&Tensor::cat(&[&a.wqk, &a.wv], 0)?)?, pack(a.out_proj.weight())?)
        else {
            return Ok(None);
        };
        let mut biases = Vec::with_capacity(position_sets.len());
        for pos in position_sets {
            let qk = blas::linear(pos, &a.wqk, Some(&a.bqk))?;
            let v = a.bv.unsqueeze(0)?.broadcast_as((pos.dim(0)?, d))?;
            biases.push(Tensor::cat(&[&qk, &v], 1)?.contiguous()?);
        }
        Ok(Some(Self { in_proj, out_proj, biases }))
    }

    /// `x` `[B, L, d]` with L one of the position sets' lengths.
    fn forward(&self, a: &MultiHeadAttention, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let d = a.d();
        let Some(bias) = for_length(&self.biases, x.dim(1)?) else {
            candle_core::bail!("packed self-attention: no positions for {} rows", x.dim(1)?);
        };
        let qkv = self.in_proj.forward(x, RowBias::PerPosition(bias), false)?;
        let (q, k, v) = (qkv.narrow(2, 0, d)?, qkv.narrow(2, d, d)?, qkv.narrow(2, 2 * d, d)?);
        let out = kernels::attention(&q, &k, &v, None, a.heads, mask, 0.0)?;
        self.out_proj.forward(&out, vector(&a.out_proj), false)
    }
}

/// Cross-attention: the query's projection with its positions, the
/// memory's keys (with its positions) and values in one product.
#[derive(Debug, Clone)]
pub struct PackedCrossAttention {
    q_proj: PackedWeight,
    kv_proj: PackedWeight,
    out_proj: PackedWeight,
    /// Per query position set, `[L, d]`.
    query_biases: Vec<Tensor>,
    /// Per memory position set, `[L, 2d]`.
    memory_biases: Vec<Tensor>,
}

impl PackedCrossAttention {
    fn new(
        a: &MultiHeadAttention,
        query_sets: &[Tensor],
        memory_sets: &[Tensor],
        precision: Precision,
    ) -> Result<Option<Self>> {
        let d = a.d();
        let pack = |w: &Tensor| PackedWeight::with_precision(w, precision);
        let (wq, wk) = (a.wqk.narrow(0, 0, d)?, a.wqk.narrow(0, d, d)?);
        let (Some(q_proj), Some(kv_proj), Some(out_proj)) =
            (pack(&wq)?, pack(&Tensor::cat(&[&wk, &a.wv], 0)?)?, pack(a.out_proj.weight())?)
        else {
            return Ok(None);
        };
        let query_biases = query_sets
            .iter()
            .map(|pos| MultiHeadAttention::project(pos, &a.wqk, &a.bqk, 0..d)?.contiguous())
            .collect::<Result<_>>()?;
        let mut memory_biases = Vec::with_capacity(memory_sets.len());
        for pos in memory_sets {
            let k = MultiHeadAttention::project(pos, &a.wqk, &a.bqk, d..2 * d)?;
            let v = a.bv.unsqueeze(0)?.broadcast_as((pos.dim(0)?, d))?;
            memory_biases.push(Tensor::cat(&[&k, &v], 1)?.contiguous()?);
        }
        Ok(Some(Self { q_proj, kv_proj, out_proj, query_biases, memory_biases }))
    }

    /// The memory's keys and values, `[B, L, d]` each (column blocks of one
    /// product); its length must be one of the memory position sets'.
    fn memory(&self, a: &MultiHeadAttention, memory: &Tensor) -> Result<KeyValues> {
        let d = a.d();
        let Some(bias) = for_length(&self.memory_biases, memory.dim(1)?) else {
            candle_core::bail!("packed cross-attention: no positions for a memory of {} tokens", memory.dim(1)?);
        };
        let kv = self.kv_proj.forward(memory, RowBias::PerPosition(bias), false)?;
        Ok(KeyValues { k: kv.narrow(2, 0, d)?, v: kv.narrow(2, d, d)? })
    }

    /// `x` `[B, L, d]` (L one of the query sets' lengths) over `memory` and then `step`.
    fn forward(&self, a: &MultiHeadAttention, x: &Tensor, memory: &KeyValues, step: &KeyValues) -> Result<Tensor> {
        let Some(bias) = for_length(&self.query_biases, x.dim(1)?) else {
            candle_core::bail!("packed cross-attention: no positions for {} queries", x.dim(1)?);
        };
        let q = self.q_proj.forward(x, RowBias::PerPosition(bias), false)?;
        let out = kernels::attention(&q, &memory.k, &memory.v, Some((&step.k, &step.v)), a.heads, None, 0.0)?;
        self.out_proj.forward(&out, vector(&a.out_proj), false)
    }
}

#[derive(Debug, Clone)]
pub struct PackedFeedForward {
    linear1: PackedWeight,
    linear2: PackedWeight,
}

impl PackedFeedForward {
    fn new(ff: &FeedForward, precision: Precision) -> Result<Option<Self>> {
        let pack = |w: &Tensor| PackedWeight::with_precision(w, precision);
        match (pack(ff.linear1.weight())?, pack(ff.linear2.weight())?) {
            (Some(linear1), Some(linear2)) => Ok(Some(Self { linear1, linear2 })),
            _ => Ok(None),
        }
    }

    fn forward(&self, ff: &FeedForward, x: &Tensor) -> Result<Tensor> {
        let h = self.linear1.forward(x, vector(&ff.linear1), true)?;
        self.linear2.forward(&h, vector(&ff.linear2), false)
    }
}
