//! Normalisation statistics, computed from the training data and stored
//! with the checkpoint: qpos mean/std, actions (and video-token dims)
//! min–max to [-1, 1].

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::weights::FieldError;

/// Smallest std and min–max range used, so constant dimensions stay finite.
const MIN_STD: f32 = 1e-2;
const MIN_RANGE: f32 = 1e-4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormStats {
    pub qpos_mean: Vec<f32>,
    pub qpos_std: Vec<f32>,
    pub action_min: Vec<f32>,
    pub action_max: Vec<f32>,
    /// Per token dimension; absent: tokens are FSQ codes, already in [-1, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_min: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_max: Option<Vec<f32>>,
}

impl NormStats {
    /// From every frame's qpos and action (rows of equal length).
    pub fn from_rows<'a>(
        qpos: impl Iterator<Item = &'a [f32]>,
        actions: impl Iterator<Item = &'a [f32]>,
    ) -> Option<Self> {
        let mut sum: Vec<f64> = Vec::new();
        let mut sq: Vec<f64> = Vec::new();
        let mut n = 0usize;
        for row in qpos {
            if sum.is_empty() {
                sum = vec![0.0; row.len()];
                sq = vec![0.0; row.len()];
            }
            for (i, &x) in row.iter().enumerate() {
                sum[i] += x as f64;
                sq[i] += (x as f64) * (x as f64);
            }
            n += 1;
        }
        let mut lo: Vec<f32> = Vec::new();
        let mut hi: Vec<f32> = Vec::new();
        for row in actions {
            if lo.is_empty() {
                lo = vec![f32::INFINITY; row.len()];
                hi = vec![f32::NEG_INFINITY; row.len()];
            }
            for (i, &x) in row.iter().enumerate() {
                lo[i] = lo[i].min(x);
                hi[i] = hi[i].max(x);
            }
        }
        if n == 0 || lo.is_empty() {
            return None;
        }
        let mean: Vec<f32> = sum.iter().map(|s| (s / n as f64) as f32).collect();
        let std = sum
            .iter()
            .zip(&sq)
            .map(|(s, q)| {
                let m = s / n as f64;
                ((q / n as f64 - m * m).max(0.0).sqrt() as f32).max(MIN_STD)
            })
            .collect();
        Some(Self { qpos_mean: mean, qpos_std: std, action_min: lo, action_max: hi, token_min: None, token_max: None })
    }

    pub fn normalize_qpos(&self, qpos: &[f32]) -> Vec<f32> {
        qpos.iter().zip(&self.qpos_mean).zip(&self.qpos_std).map(|((x, m), s)| (x - m) / s).collect()
    }

    pub fn normalize_action(&self, action: &[f32]) -> Vec<f32> {
        minmax(action, &self.action_min, &self.action_max)
    }

    pub fn normalize_tokens(&self, token: &[f32]) -> Vec<f32> {
        match (&self.token_min, &self.token_max) {
            (Some(lo), Some(hi)) => {
                let d = lo.len();
                token.chunks(d).flat_map(|t| minmax(t, lo, hi)).collect()
            }
            _ => token.to_vec(),
        }
    }

    /// Actions `[…, action_dim]` from [-1, 1] back to raw units.
    pub fn denormalize_actions(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        from_unit_range(x, &self.action_min, &self.action_max)
    }

    /// Tokens `[…, token_dim]` back from [-1, 1]; as they are without token statistics.
    pub fn denormalize_tokens(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match (&self.token_min, &self.token_max) {
            (Some(lo), Some(hi)) => from_unit_range(x, lo, hi),
            _ => Ok(x.clone()),
        }
    }

    /// The first inconsistency with the configuration's dimensions.
    pub fn check(&self, state_dim: usize, action_dim: usize, token_dim: usize) -> Result<(), FieldError> {
        let fields = [
            ("qpos_mean", self.qpos_mean.len(), state_dim),
            ("qpos_std", self.qpos_std.len(), state_dim),
            ("action_min", self.action_min.len(), action_dim),
            ("action_max", self.action_max.len(), action_dim),
        ];
        for (name, got, want) in fields {
            if got != want {
                return Err(FieldError::new(name, format!("has {got} values, the config needs {want}")));
            }
        }
        for (name, v) in [("token_min", &self.token_min), ("token_max", &self.token_max)] {
            if let Some(v) = v {
                if v.len() != token_dim {
                    return Err(FieldError::new(name, format!("has {} values, the config needs {token_dim}", v.len())));
                }
            }
        }
        if self.qpos_std.iter().any(|s| !(*s > 0.0)) {
            return Err(FieldError::new("qpos_std", "must be positive"));
        }
        Ok(())
    }
}

fn minmax(x: &[f32], lo: &[f32], hi: &[f32]) -> Vec<f32> {
    x.iter().zip(lo).zip(hi).map(|((x, l), h)| 2.0 * (x - l) / (h - l).max(MIN_RANGE) - 1.0).collect()
}

/// The inverse of `minmax` over the last dimension.
fn from_unit_range(x: &Tensor, lo: &[f32], hi: &[f32]) -> candle_core::Result<Tensor> {
    let lo = Tensor::new(lo, x.device())?;
    let hi = Tensor::new(hi, x.device())?;
    let range = (hi - &lo)?.clamp(MIN_RANGE, f32::MAX)?;
    ((x + 1.0)? / 2.0)?.broadcast_mul(&range)?.broadcast_add(&lo)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_ranges() {
        let q = [vec![0.0f32, 1.0], vec![2.0, 1.0]];
        let a = [vec![-1.0f32, 5.0], vec![3.0, 5.0]];
        let s = NormStats::from_rows(q.iter().map(|r| r.as_slice()), a.iter().map(|r| r.as_slice())).unwrap();
        assert_eq!(s.qpos_mean, vec![1.0, 1.0]);
        assert_eq!(s.qpos_std, vec![1.0, MIN_STD]);
        assert_eq!(s.normalize_action(&[-1.0, 5.0]), vec![-1.0, -1.0]);
        assert_eq!(s.normalize_action(&[3.0, 5.0])[0], 1.0);
        let unit = Tensor::new(s.normalize_action(&[0.5, 5.0]).as_slice(), &candle_core::Device::Cpu).unwrap();
        let back = s.denormalize_actions(&unit).unwrap().to_vec1::<f32>().unwrap();
        assert!((back[0] - 0.5).abs() < 1e-6 && (back[1] - 5.0).abs() < 1e-6);
        assert!(s.check(2, 2, 150).is_ok());
        assert_eq!(s.check(14, 2, 150).unwrap_err().field, "qpos_mean");
    }
}
