//! DDPM noising and the DDIM sampler (POLICY.md): `squaredcos_cap_v2` betas,
//! the model predicts the clean sample x0, x0 clipped to [-1, 1], eta 0.

use candle_core::{Result, Tensor};

/// ᾱ of the `squaredcos_cap_v2` schedule over `steps` training steps.
#[derive(Debug, Clone)]
pub struct NoiseSchedule {
    pub alphas_cumprod: Vec<f64>,
}

impl NoiseSchedule {
    pub fn squaredcos_cap_v2(steps: usize) -> Self {
        let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let mut cumprod = 1.0;
        let alphas_cumprod = (0..steps)
            .map(|i| {
                let t1 = i as f64 / steps as f64;
                let t2 = (i + 1) as f64 / steps as f64;
                let beta = (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999);
                cumprod *= 1.0 - beta;
                cumprod
            })
            .collect();
        Self { alphas_cumprod }
    }

    pub fn train_steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// `x_k = √ᾱ_k·x0 + √(1−ᾱ_k)·ε`, one step k per sample (dimension 0).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, steps: &[usize]) -> Result<Tensor> {
        let b = x0.dim(0)?;
        let rank = x0.rank();
        let per_sample = |f: &dyn Fn(f64) -> f64| -> Result<Tensor> {
            let v: Vec<f32> = steps.iter().map(|&k| f(self.alphas_cumprod[k]) as f32).collect();
            let mut shape = vec![b];
            shape.extend(std::iter::repeat_n(1, rank - 1));
            Tensor::from_vec(v, shape, x0.device())
        };
        let a = per_sample(&|ab| ab.sqrt())?;
        let s = per_sample(&|ab| (1.0 - ab).sqrt())?;
        x0.broadcast_mul(&a)? + noise.broadcast_mul(&s)?
    }
}

/// The DDIM sampler's timesteps (90, 80, …, 0 for 100/10) and its update.
#[derive(Debug, Clone)]
pub struct Ddim {
    schedule: NoiseSchedule,
    pub timesteps: Vec<usize>,
    step_ratio: usize,
}

impl Ddim {
    pub fn new(schedule: NoiseSchedule, inference_steps: usize) -> Self {
        let step_ratio = schedule.train_steps() / inference_steps;
        let timesteps = (0..inference_steps).rev().map(|i| i * step_ratio).collect();
        Self { schedule, timesteps, step_ratio }
    }

    /// ᾱ at step t and at the step after it (1 past the last step).
    pub fn alphas(&self, t: usize) -> (f64, f64) {
        let prev = t.checked_sub(self.step_ratio).map_or(1.0, |p| self.schedule.alphas_cumprod[p]);
        (self.schedule.alphas_cumprod[t], prev)
    }

    /// One deterministic step from `x_t` given the model's x0. As in the
    /// reference sampler, ε comes from the unclipped x0 and the clipped x0
    /// enters the update.
    pub fn step(&self, x0: &Tensor, x_t: &Tensor, t: usize) -> Result<Tensor> {
        let (ab, ab_prev) = self.alphas(t);
        let eps = ((x_t - (x0 * ab.sqrt())?)? / (1.0 - ab).sqrt())?;
        let x0 = x0.clamp(-1f32, 1f32)?;
        (x0 * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn closed_form(t: f64) -> f64 {
        ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2)
    }

    #[test]
    fn alphas_match_the_closed_form() {
        let s = NoiseSchedule::squaredcos_cap_v2(100);
        // Without the 0.999 cap, ᾱ_i = f((i+1)/T) / f(0).
        for i in [0, 1, 10, 50, 90, 98] {
            let expect = closed_form((i + 1) as f64 / 100.0) / closed_form(0.0);
            assert!((s.alphas_cumprod[i] - expect).abs() < 1e-9, "step {i}");
        }
        // The last beta is capped at 0.999.
        let last = s.alphas_cumprod[99] / s.alphas_cumprod[98];
        assert!((last - 0.001).abs() < 1e-12);
        assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn timesteps_are_spaced_by_ten() {
        let d = Ddim::new(NoiseSchedule::squaredcos_cap_v2(100), 10);
        assert_eq!(d.timesteps, vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        assert_eq!(d.alphas(0).1, 1.0);
    }

    #[test]
    fn one_step_matches_a_hand_computation() {
        let d = Ddim::new(NoiseSchedule::squaredcos_cap_v2(100), 10);
        let (ab, ab_prev) = d.alphas(50);
        let x_t = [0.3f32, -0.8, 2.0];
        let x0 = [0.5f32, -1.5, 0.9];
        let dev = Device::Cpu;
        let out = d
            .step(&Tensor::new(&x0, &dev).unwrap(), &Tensor::new(&x_t, &dev).unwrap(), 50)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for i in 0..3 {
            let eps = (x_t[i] as f64 - ab.sqrt() * x0[i] as f64) / (1.0 - ab).sqrt();
            let clipped = (x0[i] as f64).clamp(-1.0, 1.0);
            let expect = ab_prev.sqrt() * clipped + (1.0 - ab_prev).sqrt() * eps;
            assert!((out[i] as f64 - expect).abs() < 1e-5, "{i}: {} vs {expect}", out[i]);
        }
        // The last step lands on the clipped x0.
        let last = d.step(&Tensor::new(&x0, &dev).unwrap(), &Tensor::new(&x_t, &dev).unwrap(), 0).unwrap();
        assert_eq!(last.to_vec1::<f32>().unwrap(), vec![0.5, -1.0, 0.9]);
    }

    #[test]
    fn noising_mixes_per_sample() {
        let s = NoiseSchedule::squaredcos_cap_v2(100);
        let dev = Device::Cpu;
        let x0 = Tensor::ones((2, 3), candle_core::DType::F32, &dev).unwrap();
        let n = Tensor::zeros((2, 3), candle_core::DType::F32, &dev).unwrap();
        let x = s.add_noise(&x0, &n, &[0, 99]).unwrap().to_vec2::<f32>().unwrap();
        assert!((x[0][0] as f64 - s.alphas_cumprod[0].sqrt()).abs() < 1e-6);
        assert!((x[1][2] as f64 - s.alphas_cumprod[99].sqrt()).abs() < 1e-6);
    }
}
