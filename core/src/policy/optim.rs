//! AdamW with decoupled weight decay (PyTorch's defaults: betas 0.9/0.999,
//! eps 1e-8), whose moments can be saved for `--resume`.

use std::collections::HashMap;

use candle_core::{backprop::GradStore, Result, Tensor, Var};

pub struct AdamW {
    params: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub steps: usize,
    pub lr: f64,
    pub weight_decay: f64,
}

/// Saved moments that do not fit the parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error("optimizer state lacks `{key}`")]
    Missing { key: String },
    #[error("optimizer state `{key}` is {found:?}, the parameter is {parameter:?}")]
    Shape { key: String, found: Vec<usize>, parameter: Vec<usize> },
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

impl AdamW {
    pub fn new(params: Vec<(String, Var)>, lr: f64, weight_decay: f64) -> Result<Self> {
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect::<Result<_>>()?;
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect::<Result<_>>()?;
        Ok(Self { params, m, v, steps: 0, lr, weight_decay })
    }

    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.steps += 1;
        let c1 = 1.0 - BETA1.powi(self.steps as i32);
        let c2 = 1.0 - BETA2.powi(self.steps as i32);
        for (i, (_, p)) in self.params.iter().enumerate() {
            // Gradients carry the op graph of the step that made them; a
            // moment built from them would keep every step's graph alive.
            let Some(g) = grads.get(p.as_tensor()).map(Tensor::detach) else { continue };
            let m = ((&self.m[i] * BETA1)? + (&g * (1.0 - BETA1))?)?;
            let v = ((&self.v[i] * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?;
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + EPS)?)?;
            let decayed = (p.as_tensor() * (1.0 - self.lr * self.weight_decay))?;
            p.set(&(decayed - (update * self.lr)?)?)?;
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(())
    }

    /// Moments keyed `m.<name>` and `v.<name>`.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    /// Restores moments saved by [`AdamW::state`]; a missing or mis-shaped one is an error.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, steps: usize) -> std::result::Result<(), StateError> {
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{name}");
                let t = state.get(&key).ok_or_else(|| StateError::Missing { key: key.clone() })?;
                if t.dims() != p.dims() {
                    return Err(StateError::Shape { key, found: t.dims().to_vec(), parameter: p.dims().to_vec() });
                }
                *slot = t.clone();
            }
        }
        self.steps = steps;
        Ok(())
    }
}

/// Cosine decay to 0 over `total` steps after a linear warm-up.
pub fn learning_rate(base: f64, step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_warms_up_then_decays() {
        assert!((learning_rate(1.0, 0, 10, 110) - 0.1).abs() < 1e-12);
        assert!((learning_rate(1.0, 9, 10, 110) - 1.0).abs() < 1e-12);
        assert!((learning_rate(1.0, 60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(learning_rate(1.0, 110, 10, 110).abs() < 1e-12);
    }

    #[test]
    fn minimises_a_quadratic() {
        let x = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], 0.1, 0.0).unwrap();
        for _ in 0..200 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
        }
        let v = x.as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| x.abs() < 0.05), "{v:?}");
    }

    #[test]
    fn moments_keep_no_graph_between_steps() {
        // A moment that remembered how it was computed would hold every
        // earlier step's activations: training memory would grow without end.
        let x = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], 0.1, 0.0).unwrap();
        for _ in 0..3 {
            let loss = (x.as_tensor().sqr().unwrap() * 2.0).unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
        }
        assert!(!opt.m[0].track_op() && !opt.v[0].track_op());
    }
}
