//! The reduced-precision (bf16) inference path against f32, on the shipped
//! trained policy (`assets/policy/sim-cube`): the same observations and
//! noise through both, the normalised actions compared.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use foresight_core::policy::{Noise, Observation, Policy, PolicyConfig, Precision};
use foresight_core::seeded;

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/policy/sim-cube")
}

fn normal(shape: &[usize], seed: u64) -> Tensor {
    let init = candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 };
    let vb = seeded::var_builder(&VarMap::new(), seed, DType::F32, &Device::Cpu);
    vb.get_with_hints(shape, "noise", init).unwrap().detach()
}

/// A table-like image with a red block at a place set by `seed`, and joint
/// positions within a standard deviation of the demonstrations' mean.
fn observation(c: &PolicyConfig, p: &Policy, seed: usize) -> Observation {
    let (h, w) = (c.image_height, c.image_width);
    let (cy, cx) = (h / 3 + seed * 7 % (h / 2), w / 4 + seed * 13 % (w / 2));
    let mut image = vec![0f32; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            let red = y.abs_diff(cy) < 4 && x.abs_diff(cx) < 4;
            let shade = 0.45 + 0.1 * (y as f32 / h as f32);
            let rgb = if red { [0.8, 0.1, 0.1] } else { [shade, shade * 0.9, shade * 0.8] };
            (0..3).for_each(|ch| image[ch * h * w + y * w + x] = rgb[ch]);
        }
    }
    let s = &p.stats;
    let qpos: Vec<f32> =
        (0..c.state_dim).map(|j| s.qpos_mean[j] + s.qpos_std[j] * ((j + seed) as f32 * 0.7).sin()).collect();
    Observation {
        images: Tensor::from_vec(image, (1, 1, 3, h, w), &Device::Cpu).unwrap(),
        qpos: Tensor::from_vec(qpos, (1, c.state_dim), &Device::Cpu).unwrap(),
    }
}

#[test]
fn bf16_actions_are_within_a_hundredth_of_f32() {
    let f32 = Policy::load_in(&shipped(), &Device::Cpu, Some(Precision::F32)).unwrap();
    let bf16 = Policy::load_in(&shipped(), &Device::Cpu, Some(Precision::Bf16)).unwrap();
    assert_eq!(f32.model.precision, Precision::F32);
    if !Precision::Bf16.runs_here() {
        // Without AVX512-BF16 the bf16 request runs the f32 kernels: exactly f32's actions.
        eprintln!("NOTE: this CPU has no AVX512-BF16; checking the f32 fallback only");
        assert_eq!(bf16.model.precision, Precision::F32);
    } else {
        assert_eq!(bf16.model.precision, Precision::Bf16);
    }
    let c = &f32.config;
    let mut worst = 0f32;
    for seed in 0..6 {
        let obs = observation(c, &f32, seed);
        let noise = Noise { actions: Some(normal(&[1, c.chunk, c.action_dim], seed as u64)), tokens: None };
        let a = f32.predict(&obs, &noise).unwrap().actions_normalized;
        let b = bf16.predict(&obs, &noise).unwrap().actions_normalized;
        let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        worst = worst.max(d);
    }
    eprintln!("max |Δ| of normalised actions, bf16 against f32: {worst:.2e}");
    assert!(worst <= 1e-2, "bf16 actions differ from f32 by up to {worst} (normalised)");
    if !Precision::Bf16.runs_here() {
        assert_eq!(worst, 0.0);
    }
}
