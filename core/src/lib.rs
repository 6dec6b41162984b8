//! The diffusion policy core: the policy (POLICY.md) and its video
//! tokenizer in candle, the CPU kernels they run on, and their checkpoints.
//! Only the processes that train or run a policy link it; what every
//! process shares is `foresight-runtime`.

// `!(x > 0.0)` is how validation rejects NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod kernels;
pub mod policy;
pub mod seeded;
#[cfg(test)]
mod testing;
pub mod tokenizer;
pub mod weights;
