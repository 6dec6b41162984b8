//! Dropout as one pass forward and one backward. The mask is never stored:
//! it is a hash of the op's seed and each element's index, so the backward
//! pass makes it again. candle's dropout draws a float per element, compares,
//! converts and multiplies (four tensors and passes) and keeps the mask for
//! the backward pass. Within [`with_dropout_seed`] the seeds follow from the
//! one given, so a training step draws the same masks each time it runs.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// Dropout with probability `p` (none at `p = 0`): ours for f32 on the CPU,
/// candle's elsewhere.
pub fn dropout(x: &Tensor, p: f64) -> Result<Tensor> {
    if p <= 0.0 {
        return Ok(x.clone());
    }
    if !(0.0..1.0).contains(&p) {
        candle_core::bail!("dropout probability has to be in [0, 1), got {p}");
    }
    if !(x.device().is_cpu() && x.dtype() == DType::F32) {
        return candle_nn::ops::dropout(x, p as f32);
    }
    x.contiguous()?.apply_op1(Dropout::new(p))
}

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

thread_local! {
    /// This thread's next dropout seed, inside [`with_dropout_seed`].
    static STREAM: Cell<Option<u64>> = const { Cell::new(None) };
}

/// Runs `f` with the dropout ops it makes on this thread seeded from
/// `seed`, in the order they are made: the same seed and the same ops give
/// the same masks. (Outside it each op's seed follows a random start.)
pub fn with_dropout_seed<T>(seed: u64, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<u64>);
    impl Drop for Restore {
        fn drop(&mut self) {
            STREAM.set(self.0);
        }
    }
    let _restore = Restore(STREAM.replace(Some(seed)));
    f()
}

/// Seeds: this thread's stream inside [`with_dropout_seed`]; else a random
/// start for the process, then one more per op.
fn next_seed() -> u64 {
    if let Some(state) = STREAM.get() {
        STREAM.set(Some(state.wrapping_add(GOLDEN)));
        return mix(state);
    }
    static NEXT: AtomicU64 = AtomicU64::new(0);
    static START: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    let start = *START.get_or_init(rand::random);
    start.wrapping_add(NEXT.fetch_add(1, Ordering::Relaxed).wrapping_mul(GOLDEN))
}

/// A dropout mask: which elements are kept, and the scale of the kept ones.
#[derive(Debug, Clone)]
pub(super) struct Dropout {
    pub(super) seed: u64,
    /// An element is kept where its 32-bit hash is at least this.
    pub(super) threshold: u32,
    pub(super) scale: f32,
}

impl Dropout {
    /// Probability `p`, and a seed of its own.
    pub(super) fn new(p: f64) -> Self {
        Self { seed: next_seed(), threshold: (p * 4_294_967_296.0) as u32, scale: (1.0 / (1.0 - p)) as f32 }
    }

    /// `v` as element `index` of the op's input becomes: `v · scale` where
    /// the mask keeps it, else 0.
    #[inline(always)]
    pub(super) fn scaled(&self, index: u64, v: f32) -> f32 {
        if hash(self.seed, index) >= self.threshold {
            v * self.scale
        } else {
            0.0
        }
    }

    /// `out[i] = x[i] · scale` where element `i` is kept, else 0.
    fn apply(&self, x: &[f32]) -> Vec<f32> {
        const CHUNK: usize = 1 << 14;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).enumerate().for_each(|(c, (o, x))| {
            let first = (c * CHUNK) as u64;
            for (i, (o, &v)) in o.iter_mut().zip(x).enumerate() {
                *o = self.scaled(first + i as u64, v);
            }
        });
        out
    }
}

/// SplitMix64's finaliser of `seed + index`, its high 32 bits.
#[inline(always)]
fn hash(seed: u64, index: u64) -> u32 {
    (mix(seed.wrapping_add(index.wrapping_mul(GOLDEN))) >> 32) as u32
}

/// SplitMix64's finaliser.
#[inline(always)]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(self.apply(super::values(s, l, "dropout")?)), Shape::from(l.dims())))
    }

    /// The same mask, on the gradient.
    fn bwd(&self, _x: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(self)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn dropout_drops_a_share_scales_the_rest_and_its_gradient_uses_the_same_mask() {
        let dev = Device::Cpu;
        let n = 100_000;
        let x = Var::from_tensor(&(Tensor::rand(0.5f32, 1.5f32, n, &dev).unwrap())).unwrap();
        let y = dropout(x.as_tensor(), 0.1).unwrap();
        let (xs, ys) = (x.as_tensor().to_vec1::<f32>().unwrap(), y.to_vec1::<f32>().unwrap());
        let dropped = ys.iter().filter(|&&v| v == 0.0).count();
        // 10 % of 100,000: 10,000 ± 95 (one standard deviation).
        assert!((9_500..10_500).contains(&dropped), "{dropped} of {n} dropped");
        for (a, b) in xs.iter().zip(&ys) {
            assert!(*b == 0.0 || (b - a / 0.9).abs() < 1e-6, "kept {a} became {b}");
        }
        // d(Σ y·probe)/dx = probe · mask · scale: zero exactly where y was dropped.
        let probe = Tensor::rand(1f32, 2f32, n, &dev).unwrap();
        let grads = (&y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let dx = grads.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for ((d, p), b) in dx.iter().zip(probe.to_vec1::<f32>().unwrap()).zip(&ys) {
            let expect = if *b == 0.0 { 0.0 } else { p / 0.9 };
            assert!((d - expect).abs() < 1e-5, "gradient {d}, expected {expect}");
        }
        // Another call draws another mask.
        let again = dropout(x.as_tensor(), 0.1).unwrap().to_vec1::<f32>().unwrap();
        assert!(again.iter().zip(&ys).any(|(a, b)| (*a == 0.0) != (*b == 0.0)));
    }

    #[test]
    fn a_seeded_run_draws_the_same_masks_again() {
        let x = Tensor::rand(0.5f32, 1.5f32, 4096, &Device::Cpu).unwrap();
        let masks = |seed| {
            with_dropout_seed(seed, || {
                // Two ops in one run: each its own mask, the same ones next time.
                let a = dropout(&x, 0.3).unwrap().to_vec1::<f32>().unwrap();
                let b = dropout(&x, 0.3).unwrap().to_vec1::<f32>().unwrap();
                assert_ne!(a, b, "two ops, one mask");
                (a, b)
            })
        };
        assert_eq!(masks(11), masks(11));
        assert_ne!(masks(11), masks(12));
        // Outside a seeded run the masks are fresh again.
        assert_ne!(dropout(&x, 0.3).unwrap().to_vec1::<f32>().unwrap(), masks(11).0);
    }
}
