//! Scripted operators: leaders that need no person. `Waves` moves every joint
//! in smooth, phase-shifted sine waves inside its limits — enough motion to
//! exercise teleop, recording and the plots on the stand-in setup.

use crate::safety::JointLimits;

#[derive(Debug, Clone)]
pub struct Waves {
    limits: JointLimits,
    period_s: f32,
    amplitude: f32,
}

impl Waves {
    pub fn new(limits: JointLimits, period_s: f32, amplitude: f32) -> Self {
        Self { limits, period_s, amplitude: amplitude.clamp(0.0, 1.0) }
    }

    /// Joint positions `t_s` seconds after the operator started.
    pub fn position(&self, t_s: f64) -> Vec<f32> {
        let w = std::f64::consts::TAU / self.period_s as f64;
        (0..self.limits.len())
            .map(|j| {
                let mid = 0.5 * (self.limits.lower[j] + self.limits.upper[j]);
                let half = 0.5 * (self.limits.upper[j] - self.limits.lower[j]);
                // Ramp in over one period so the follower is not yanked at start.
                let ramp = (t_s / self.period_s as f64).min(1.0) as f32;
                let phase = 0.7 * j as f64;
                mid + ramp * self.amplitude * half * (w * t_s + phase).sin() as f32
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stays_inside_the_limits_and_moves() {
        let limits = JointLimits::new(vec![-1.0, 0.0, -3.0], vec![1.0, 0.5, 3.0]).unwrap();
        let w = Waves::new(limits.clone(), 2.0, 0.9);
        assert_eq!(w.position(0.0), limits.middle());
        let mut moved = false;
        for k in 0..500 {
            let q = w.position(k as f64 * 0.01);
            assert_eq!(limits.violation(&q, 0.0), None);
            moved |= (q[2] - 0.0).abs() > 1.0;
        }
        assert!(moved);
    }
}
