//! Helpers the unit tests share.

use candle_core::{Tensor, Var};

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
