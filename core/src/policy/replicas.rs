//! Data-parallel training steps on the CPU: the batch split in parts, each
//! part's forward and backward pass on a thread of its own, the gradients
//! summed.
//!
//! A training step of the shipped recipe is thousands of small candle ops,
//! and spreading each op over both cores gained 3 % (3.45 → 3.57 steps/s,
//! AMD EPYC, 2 cores): the threads mostly wait for each other. Two halves
//! of the batch, one per core, each on one thread, ran at 1.7–2.0× one
//! thread's rate on the whole batch.
//!
//! Each part's loss is its mean scaled by its share of the batch, so the
//! parts' losses and gradients sum to the whole batch's. A part runs inside
//! a one-thread rayon pool of its own, so the kernels' own `rayon` loops
//! stay on that thread; candle's own thread pool should be one thread
//! (`CANDLE_NUM_THREADS=1`, see [`single_threaded_candle`]), or the parts
//! take turns on its lock. Each part's dropout masks follow from the step's
//! seed and the part's index, so a step is the same however its threads
//! are scheduled.

use std::ops::Range;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor};

use super::train::Batch;
use crate::kernels::with_dropout_seed;

/// One thread per part.
pub struct Replicas {
    pools: Vec<rayon::ThreadPool>,
}

/// A part's loss (scaled to its share), its action L1 and token MSE
/// (scaled the same way), and its gradients.
pub struct PartResult {
    pub loss: Tensor,
    pub action_l1: f32,
    pub token_mse: f32,
    pub grads: GradStore,
}

impl Replicas {
    /// `n` parts (at least 2), each with a thread of its own.
    pub fn new(n: usize) -> Result<Self> {
        let pools = (0..n.max(2))
            .map(|i| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .thread_name(move |_| format!("train-part-{i}"))
                    .build()
                    .map_err(|e| candle_core::Error::Msg(format!("training thread {i}: {e}")))
            })
            .collect::<Result<_>>()?;
        Ok(Self { pools })
    }

    pub fn len(&self) -> usize {
        self.pools.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pools.is_empty()
    }

    /// `loss(part)` and its backward pass for each part of `batch`, in
    /// parallel, dropout seeded from `seed`; the summed loss, L1, MSE and
    /// gradients.
    pub fn step<F>(&self, batch: &Batch, seed: u64, loss: F) -> Result<PartResult>
    where
        F: Fn(&Batch) -> Result<(Tensor, f32, f32)> + Sync,
    {
        let n = batch.len();
        let parts = split(n, self.pools.len());
        let results: Vec<Result<PartResult>> = std::thread::scope(|s| {
            let loss = &loss;
            let handles: Vec<_> = parts
                .iter()
                .zip(&self.pools)
                .enumerate()
                .map(|(i, (range, pool))| {
                    let range = range.clone();
                    let seed = part_seed(seed, i);
                    s.spawn(move || pool.install(|| with_dropout_seed(seed, || part_step(batch, range, n, loss))))
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
        });
        let mut results = results.into_iter();
        let mut total = results.next().expect("at least one part")?;
        for r in results {
            let r = r?;
            total.loss = (total.loss + r.loss)?;
            total.action_l1 += r.action_l1;
            total.token_mse += r.token_mse;
            total.grads.extend(r.grads)?;
        }
        Ok(total)
    }
}

/// Part `i`'s dropout seed in a step seeded `seed`.
fn part_seed(seed: u64, i: usize) -> u64 {
    seed ^ (i as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

fn part_step<F>(batch: &Batch, range: Range<usize>, n: usize, loss: &F) -> Result<PartResult>
where
    F: Fn(&Batch) -> Result<(Tensor, f32, f32)>,
{
    let share = range.len() as f64 / n as f64;
    let (l, l1, mse) = loss(&batch.part(range)?)?;
    let l = (l * share)?;
    let grads = l.backward()?;
    Ok(PartResult { loss: l, action_l1: l1 * share as f32, token_mse: mse * share as f32, grads })
}

/// `n` samples in `parts` contiguous ranges as even as can be (none empty).
fn split(n: usize, parts: usize) -> Vec<Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    (0..parts).map(|i| n * i / parts..n * (i + 1) / parts).collect()
}

/// Makes candle's own CPU thread pool a single thread, unless
/// `CANDLE_NUM_THREADS` says otherwise. For a process that trains with
/// [`Replicas`]; call it before the first tensor op (candle reads it once).
pub fn single_threaded_candle() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_cover_the_batch_evenly() {
        assert_eq!(split(8, 2), [0..4, 4..8]);
        assert_eq!(split(7, 2), [0..3, 3..7]);
        assert_eq!(split(1, 2), vec![0..1]);
        assert_eq!(split(5, 3), [0..1, 1..3, 3..5]);
    }
}
