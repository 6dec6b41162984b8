//! Helpers the unit tests share.

use candle_core::{Tensor, Var, D};

/// Draws in [-1, 1) from a linear congruential generator started at
/// `seed`: plain f32 inputs, the same every run, for kernels checked
/// against sums in f64.
pub fn uniform(mut seed: u64) -> impl FnMut() -> f32 {
    move || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// The largest absolute difference between two tensors of one shape.
pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// `ours` and `theirs` agree, and so do the gradients of `Σ out·probe` for
/// each of `vars` (relative to the largest of `theirs`).
pub fn assert_same(ours: &Tensor, theirs: &Tensor, probe: &Tensor, vars: &[&Var], what: &str) {
    assert!(max_diff(ours, theirs) < 1e-5, "{what}: {}", max_diff(ours, theirs));
    let g1 = (ours * probe).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (theirs * probe).unwrap().sum_all().unwrap().backward().unwrap();
    for v in vars {
        let (a, b) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
        assert_eq!(a.dims(), v.dims());
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(max_diff(a, b) < 1e-4 * scale.max(1.0), "{what}: {}", max_diff(a, b));
    }
}

/// Multi-head attention from candle's ops, the way the transformer composed
/// it before the fused kernels: split the heads, scale, mask, softmax,
/// weighted values. `q` `[B, Lq, d]`, `k` and `v` `[B, Lk, d]`.
pub fn composed_attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, mask: Option<&Tensor>) -> Tensor {
    let split = |x: &Tensor| {
        let (b, l, d) = x.dims3().unwrap();
        x.reshape((b, l, heads, d / heads)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap()
    };
    let (b, l, d) = q.dims3().unwrap();
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let mut s = (split(q) * scale).unwrap().matmul(&split(k).t().unwrap().contiguous().unwrap()).unwrap();
    if let Some(m) = mask {
        s = s.broadcast_add(m).unwrap();
    }
    let w = candle_nn::ops::softmax(&s, D::Minus1).unwrap();
    w.matmul(&split(v)).unwrap().transpose(1, 2).unwrap().reshape((b, l, d)).unwrap()
}
