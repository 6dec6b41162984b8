//! AdamW with decoupled weight decay (PyTorch's defaults: betas 0.9/0.999,
//! eps 1e-8), whose moments can be saved for `--resume`.
//!
//! For f32 on the CPU a parameter's update is three passes in place (each
//! moment, then the parameter). Composed from candle's ops it was eleven
//! passes with a fresh tensor each, for every parameter at every step.

use std::collections::HashMap;

use candle_core::{backprop::GradStore, CpuStorage, DType, InplaceOp2, InplaceOp3, Layout, Result, Tensor, Var};
use rayon::prelude::*;

use crate::kernels::values;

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
    #[error("optimizer state `{key}`: {message}")]
    Tensor { key: String, message: String },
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
            if in_place(&[p.as_tensor(), &self.m[i], &self.v[i], &g]) {
                let g = g.contiguous()?;
                self.m[i].inplace_op2(&g, &Moment { beta: BETA1 as f32, squared: false })?;
                self.v[i].inplace_op2(&g, &Moment { beta: BETA2 as f32, squared: true })?;
                let update = Update {
                    lr: self.lr as f32,
                    decay: (1.0 - self.lr * self.weight_decay) as f32,
                    c1: c1 as f32,
                    c2: c2 as f32,
                };
                p.as_tensor().inplace_op3(&self.m[i], &self.v[i], &update)?;
                continue;
            }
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
            // Copies: the moments change in place at the next step.
            out.insert(format!("m.{name}"), self.m[i].copy().expect("a copy on the moment's device"));
            out.insert(format!("v.{name}"), self.v[i].copy().expect("a copy on the moment's device"));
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
                // A copy of its own, as the moments change in place.
                *slot = t.copy().map_err(|e| StateError::Tensor { key, message: e.to_string() })?;
            }
        }
        self.steps = steps;
        Ok(())
    }
}

/// Whether the in-place update can run: f32 on the CPU, contiguous, one shape.
fn in_place(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous() && t.dims() == ts[0].dims())
}

/// A contiguous f32 tensor's values, to write in place.
fn values_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> Result<&'a mut [f32]> {
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("adamw: a tensor is not contiguous") };
    match s {
        CpuStorage::F32(v) => Ok(&mut v[start..end]),
        _ => candle_core::bail!("adamw: a tensor is not f32"),
    }
}

const CHUNK: usize = 1 << 14;

/// A moment, in place: `m ← β·m + (1 − β)·g` (`g²` for the second).
struct Moment {
    beta: f32,
    squared: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }

    fn cpu_fwd(&self, dst: &mut CpuStorage, dst_l: &Layout, g: &CpuStorage, gl: &Layout) -> Result<()> {
        let (m, g) = (values_mut(dst, dst_l)?, values(g, gl, "adamw")?);
        let (beta, squared) = (self.beta, self.squared);
        m.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)).for_each(|(m, g)| {
            for (m, &g) in m.iter_mut().zip(g) {
                *m = beta * *m + (1.0 - beta) * if squared { g * g } else { g };
            }
        });
        Ok(())
    }
}

/// The parameter, in place: `p ← p·decay − lr · (m/c1) / (√(v/c2) + ε)`.
#[derive(Clone, Copy)]
struct Update {
    lr: f32,
    decay: f32,
    c1: f32,
    c2: f32,
}

impl InplaceOp3 for Update {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        m: &CpuStorage,
        ml: &Layout,
        v: &CpuStorage,
        vl: &Layout,
    ) -> Result<()> {
        let (p, m, v) = (values_mut(dst, dst_l)?, values(m, ml, "adamw")?, values(v, vl, "adamw")?);
        let Update { lr, decay, c1, c2 } = *self;
        p.par_chunks_mut(CHUNK).zip(m.par_chunks(CHUNK).zip(v.par_chunks(CHUNK))).for_each(|(p, (m, v))| {
            for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
                *p = *p * decay - lr * (m / c1) / ((v / c2).sqrt() + EPS as f32);
            }
        });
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

    #[test]
    fn the_in_place_update_matches_the_composed_one() {
        // Two copies of one parameter; one optimiser sees it as f64, where
        // the composed ops run, and is compared after each step.
        let dev = Device::Cpu;
        let start = Tensor::randn(0f32, 1f32, (3, 70), &dev).unwrap();
        let (ours, theirs) =
            (Var::from_tensor(&start).unwrap(), Var::from_tensor(&start.to_dtype(DType::F64).unwrap()).unwrap());
        let mut fast = AdamW::new(vec![("w".into(), ours.clone())], 0.05, 0.01).unwrap();
        let mut slow = AdamW::new(vec![("w".into(), theirs.clone())], 0.05, 0.01).unwrap();
        let target = Tensor::randn(0f32, 1f32, (3, 70), &dev).unwrap();
        for step in 0..5 {
            let loss =
                |x: &Tensor| (x - target.to_dtype(x.dtype()).unwrap()).unwrap().sqr().unwrap().sum_all().unwrap();
            fast.step(&loss(ours.as_tensor()).backward().unwrap()).unwrap();
            slow.step(&loss(theirs.as_tensor()).backward().unwrap()).unwrap();
            let d = crate::testing::max_diff(ours.as_tensor(), &theirs.as_tensor().to_dtype(DType::F32).unwrap());
            assert!(d < 1e-5, "step {step}: {d}");
        }
        // The saved moments are the ones in use, and a copy.
        let state = fast.state();
        assert_eq!(crate::testing::max_diff(&state["m.w"], &fast.m[0]), 0.0);
        fast.step(&(ours.as_tensor().sum_all().unwrap()).backward().unwrap()).unwrap();
        assert!(
            crate::testing::max_diff(&state["m.w"], &fast.m[0]) > 0.0,
            "the saved moment changed with the optimiser's"
        );
    }
}
