//! The inference path of layers whose weights no longer change
//! ([`super::EncoderLayer::freeze`], [`super::DecoderLayer::freeze`]).
//!
//! Each weight is packed once for [`PackedWeight`], and the positions'
//! share of every projection is computed once per position set, since
//! `(x + pos)·Wᵀ + b = x·Wᵀ + (pos·Wᵀ + b)`: q, k and v of a self-attention
//! then come from one product with a per-position bias. Position sets are
//! told apart by their length (the action queries alone; with the video
//! queries; the memory).

use candle_core::{Result, Tensor};

use super::{FeedForward, KeyValues, MultiHeadAttention};
use crate::kernels::{self, blas, PackedWeight, RowBias};
use crate::policy::nn::Linear;

fn vector(l: &Linear) -> RowBias<'_> {
    RowBias::Vector(l.bias())
}

/// The bias for `l` positions, if one was made.
fn for_length(biases: &[Tensor], l: usize) -> Option<&Tensor> {
    biases.iter().find(|b| b.dim(0).is_ok_and(|n| n == l))
}

/// Self-attention with positions on q and k (none on v), then the output
/// projection.
#[derive(Debug, Clone)]
pub(super) struct FrozenSelfAttention {
    in_proj: PackedWeight,
    out_proj: PackedWeight,
    /// Per position set, `[L, 3d]`.
    biases: Vec<Tensor>,
}

impl FrozenSelfAttention {
    pub fn new(a: &MultiHeadAttention, position_sets: &[Tensor]) -> Result<Option<Self>> {
        let d = a.d();
        let (Some(in_proj), Some(out_proj)) =
            (PackedWeight::new(&Tensor::cat(&[&a.wqk, &a.wv], 0)?)?, PackedWeight::new(a.out_proj.weight())?)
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

    pub fn fits(&self, l: usize) -> bool {
        for_length(&self.biases, l).is_some()
    }

    /// `x` `[B, L, d]` with L one of the position sets' lengths ([`Self::fits`]).
    pub fn forward(&self, a: &MultiHeadAttention, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let d = a.d();
        let Some(bias) = for_length(&self.biases, x.dim(1)?) else {
            candle_core::bail!("frozen self-attention: no positions for {} rows", x.dim(1)?);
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
pub(super) struct FrozenCrossAttention {
    q_proj: PackedWeight,
    kv_proj: PackedWeight,
    out_proj: PackedWeight,
    /// Per query position set, `[L, d]`.
    query_biases: Vec<Tensor>,
    /// Per memory position set, `[L, 2d]`.
    memory_biases: Vec<Tensor>,
}

impl FrozenCrossAttention {
    pub fn new(a: &MultiHeadAttention, query_sets: &[Tensor], memory_sets: &[Tensor]) -> Result<Option<Self>> {
        let d = a.d();
        let (wq, wk) = (a.wqk.narrow(0, 0, d)?, a.wqk.narrow(0, d, d)?);
        let (Some(q_proj), Some(kv_proj), Some(out_proj)) = (
            PackedWeight::new(&wq)?,
            PackedWeight::new(&Tensor::cat(&[&wk, &a.wv], 0)?)?,
            PackedWeight::new(a.out_proj.weight())?,
        ) else {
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

    pub fn fits(&self, l: usize) -> bool {
        for_length(&self.query_biases, l).is_some()
    }

    /// The memory's keys and values, `[B, L, d]` each (column blocks of one
    /// product), if its length is one of the memory position sets'.
    pub fn memory(&self, a: &MultiHeadAttention, memory: &Tensor) -> Result<Option<KeyValues>> {
        let d = a.d();
        let Some(bias) = for_length(&self.memory_biases, memory.dim(1)?) else { return Ok(None) };
        let kv = self.kv_proj.forward(memory, RowBias::PerPosition(bias), false)?;
        Ok(Some(KeyValues { k: kv.narrow(2, 0, d)?, v: kv.narrow(2, d, d)? }))
    }

    /// `x` `[B, L, d]` ([`Self::fits`]) over `memory` and then `step`.
    pub fn forward(&self, a: &MultiHeadAttention, x: &Tensor, memory: &KeyValues, step: &KeyValues) -> Result<Tensor> {
        let Some(bias) = for_length(&self.query_biases, x.dim(1)?) else {
            candle_core::bail!("frozen cross-attention: no positions for {} queries", x.dim(1)?);
        };
        let q = self.q_proj.forward(x, RowBias::PerPosition(bias), false)?;
        let out = kernels::attention(&q, &memory.k, &memory.v, Some((&step.k, &step.v)), a.heads, None, 0.0)?;
        self.out_proj.forward(&out, vector(&a.out_proj), false)
    }
}

#[derive(Debug, Clone)]
pub(super) struct FrozenFeedForward {
    linear1: PackedWeight,
    linear2: PackedWeight,
}

impl FrozenFeedForward {
    pub fn new(ff: &FeedForward) -> Result<Option<Self>> {
        match (PackedWeight::new(ff.linear1.weight())?, PackedWeight::new(ff.linear2.weight())?) {
            (Some(linear1), Some(linear2)) => Ok(Some(Self { linear1, linear2 })),
            _ => Ok(None),
        }
    }

    pub fn forward(&self, ff: &FeedForward, x: &Tensor) -> Result<Tensor> {
        let h = self.linear1.forward(x, vector(&ff.linear1), true)?;
        self.linear2.forward(&h, vector(&ff.linear2), false)
    }
}
