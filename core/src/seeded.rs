//! Initial weights drawn from a seed. candle's CPU random tensors come from
//! an unseeded thread-local generator (it refuses `set_seed` on the CPU), so
//! two tokenizer runs with the same `--seed` began from different weights
//! and ended up to half a dB apart on the same frames.

use std::sync::Mutex;

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// A builder that creates each new variable in `varmap` with values drawn
/// in creation order from `seed`; the model's constructor then fixes them.
pub fn var_builder(varmap: &VarMap, seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    let backend = Seeded { map: varmap.clone(), rng: Mutex::new(StdRng::seed_from_u64(seed)) };
    VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
}

struct Seeded {
    map: VarMap,
    rng: Mutex<StdRng>,
}

impl Seeded {
    fn sample(&self, init: Init, shape: &Shape) -> Vec<f32> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().unwrap_or_else(|e| e.into_inner());
        let mut uniform = |lo: f64, up: f64| (0..n).map(|_| rng.random_range(lo..up) as f32).collect();
        match init {
            Init::Const(v) => vec![v as f32; n],
            Init::Uniform { lo, up } => uniform(lo, up),
            Init::Randn { mean, stdev } => normal(&mut rng, n, mean, stdev),
            Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => uniform(-(3f64.sqrt()) * std, 3f64.sqrt() * std),
                    NormalOrUniform::Normal => normal(&mut rng, n, 0.0, std),
                }
            }
        }
    }
}

/// A tensor of `shape` drawn from N(0, 1) by `rng` (see [`normal`]).
pub fn standard_normal(rng: &mut StdRng, shape: impl Into<Shape>, device: &Device) -> Result<Tensor> {
    let shape = shape.into();
    Tensor::from_vec(normal(rng, shape.elem_count(), 0.0, 1.0), shape, device)
}

/// `n` draws from N(mean, stdev²) (Box–Muller), for seeded noise as well as weights.
pub fn normal(rng: &mut StdRng, n: usize, mean: f64, stdev: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
        let r = (-2.0 * u.ln()).sqrt();
        let a = std::f64::consts::TAU * v;
        out.push((mean + stdev * r * a.cos()) as f32);
        out.push((mean + stdev * r * a.sin()) as f32);
    }
    out.truncate(n);
    out
}

impl SimpleBackend for Seeded {
    fn get(&self, shape: Shape, name: &str, init: Init, dtype: DType, device: &Device) -> Result<Tensor> {
        let mut data = self.map.data().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(var) = data.get(name) {
            if var.shape() != &shape {
                candle_core::bail!("{name}: created as {:?}, asked for as {shape:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = Tensor::from_vec(self.sample(init, &shape), shape, device)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&values)?;
        data.insert(name.to_string(), var.clone());
        Ok(var.as_tensor().clone())
    }

    fn get_unchecked(&self, name: &str, dtype: DType, device: &Device) -> Result<Tensor> {
        self.map.get_unchecked(name, dtype, device)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().unwrap_or_else(|e| e.into_inner()).contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_weights_and_inits_keep_their_laws() {
        let dev = Device::Cpu;
        let draw = |seed: u64| {
            let map = VarMap::new();
            let vb = var_builder(&map, seed, DType::F32, &dev);
            let w = vb.get_with_hints((400, 50), "w", Init::Randn { mean: 1.0, stdev: 2.0 }).unwrap();
            let u = vb.get_with_hints(1000, "u", Init::Uniform { lo: -0.5, up: 0.25 }).unwrap();
            let c = vb.get_with_hints(3, "c", Init::Const(0.7)).unwrap();
            // Asked again, a variable is the one created.
            assert_eq!(vb.get((400, 50), "w").unwrap().to_vec2::<f32>().unwrap(), w.to_vec2::<f32>().unwrap());
            assert!(vb.get((3, 3), "c").is_err(), "another shape is an error");
            (
                w.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                u.to_vec1::<f32>().unwrap(),
                c.to_vec1::<f32>().unwrap(),
            )
        };
        let (a, b, other) = (draw(3), draw(3), draw(4));
        assert_eq!(a, b);
        assert_ne!(a.0, other.0);
        let (w, u, c) = a;
        let mean = w.iter().map(|&x| x as f64).sum::<f64>() / w.len() as f64;
        let var = w.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / w.len() as f64;
        assert!((mean - 1.0).abs() < 0.05 && (var.sqrt() - 2.0).abs() < 0.05, "{mean} {var}");
        assert!(u.iter().all(|&x| (-0.5..0.25).contains(&x)));
        assert_eq!(c, vec![0.7; 3]);
    }
}
