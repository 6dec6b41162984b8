//! Finite scalar quantisation (Mentzer et al. 2023) as Cosmos uses it: each
//! latent channel is bounded with a shifted tanh, rounded to one of `L`
//! levels and rescaled into [-1, 1] (`round(bound(z)) / (L // 2)`).

use candle_core::{DType, Result, Tensor};

#[derive(Debug, Clone)]
pub struct Fsq {
    levels: Vec<u32>,
}

impl Fsq {
    pub fn new(levels: &[u32]) -> Self {
        Self { levels: levels.to_vec() }
    }

    pub fn dim(&self) -> usize {
        self.levels.len()
    }

    pub fn codebook_size(&self) -> u64 {
        self.levels.iter().map(|&l| l as u64).product()
    }

    /// Per level: (half_l, offset, shift, half_width) of the bound.
    fn constants(&self) -> Vec<(f64, f64, f64, f64)> {
        const EPS: f64 = 1e-3;
        self.levels
            .iter()
            .map(|&l| {
                let half_l = (l as f64 - 1.0) * (1.0 + EPS) / 2.0;
                let offset = if l % 2 == 0 { 0.5 } else { 0.0 };
                let shift = (offset / half_l).atanh();
                (half_l, offset, shift, (l / 2) as f64)
            })
            .collect()
    }

    /// Per-channel constants as a `[1, …, C, 1, 1]`-broadcastable tensor.
    fn per_channel(&self, values: Vec<f32>, like: &Tensor, channel_dim: usize) -> Result<Tensor> {
        let mut shape = vec![1; like.rank()];
        shape[channel_dim] = values.len();
        Tensor::from_vec(values, shape, like.device())?.to_dtype(like.dtype())
    }

    /// Quantises `z` (channels on `channel_dim`) into codes in [-1, 1]. In
    /// training the rounding passes gradients straight through.
    pub fn quantize(&self, z: &Tensor, channel_dim: usize, train: bool) -> Result<Tensor> {
        let c = self.constants();
        let shift = self.per_channel(c.iter().map(|k| k.2 as f32).collect(), z, channel_dim)?;
        let half_l = self.per_channel(c.iter().map(|k| k.0 as f32).collect(), z, channel_dim)?;
        let offset = self.per_channel(c.iter().map(|k| k.1 as f32).collect(), z, channel_dim)?;
        let inv_width = self.per_channel(c.iter().map(|k| (1.0 / k.3) as f32).collect(), z, channel_dim)?;
        let bounded = z.broadcast_add(&shift)?.tanh()?.broadcast_mul(&half_l)?.broadcast_sub(&offset)?;
        let rounded = if train { (&bounded + (bounded.round()? - &bounded)?.detach())? } else { bounded.round()? };
        rounded.broadcast_mul(&inv_width)
    }

    /// Codes (channels last) → codebook indices, `Σ level_index · basis`.
    pub fn codes_to_indices(&self, codes: &[f32]) -> Vec<u32> {
        let d = self.dim();
        codes
            .chunks(d)
            .map(|code| {
                let mut index = 0u32;
                let mut basis = 1u32;
                for (v, &l) in code.iter().zip(&self.levels) {
                    let half = (l / 2) as f32;
                    let q = (v * half + half).round().clamp(0.0, (l - 1) as f32) as u32;
                    index += q * basis;
                    basis *= l;
                }
                index
            })
            .collect()
    }

    /// Codebook indices → codes (channels last).
    pub fn indices_to_codes(&self, indices: &[u32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(indices.len() * self.dim());
        for &i in indices {
            let mut rest = i;
            for &l in &self.levels {
                let q = rest % l;
                rest /= l;
                let half = (l / 2) as f32;
                out.push((q as f32 - half) / half);
            }
        }
        out
    }

    /// Every code value a channel can take.
    pub fn grid(&self, channel: usize) -> Vec<f32> {
        let l = self.levels[channel];
        let half = (l / 2) as f32;
        (0..l).map(|q| (q as f32 - half) / half).collect()
    }

    /// Snaps arbitrary values (e.g. a policy's predicted codes) to the nearest
    /// code, channel on `channel_dim`: what the decoder was trained on.
    pub fn snap(&self, codes: &Tensor, channel_dim: usize) -> Result<Tensor> {
        let c = self.constants();
        let width = self.per_channel(c.iter().map(|k| k.3 as f32).collect(), codes, channel_dim)?;
        let lo = self.per_channel(c.iter().map(|k| -(k.3 as f32)).collect(), codes, channel_dim)?;
        let hi = self.per_channel(self.levels.iter().map(|&l| (l - 1 - l / 2) as f32).collect(), codes, channel_dim)?;
        let q = codes.to_dtype(DType::F32)?.broadcast_mul(&width)?.round()?;
        q.broadcast_maximum(&lo)?.broadcast_minimum(&hi)?.broadcast_div(&width)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn fsq() -> Fsq {
        Fsq::new(&[8, 8, 8, 5, 5, 5])
    }

    #[test]
    fn codes_stay_in_range_on_the_grid() {
        let z = (Tensor::randn(0f32, 4f32, (2, 6, 3, 5), &Device::Cpu).unwrap()).contiguous().unwrap();
        let q = fsq().quantize(&z, 1, false).unwrap();
        let v = q.permute((0, 2, 3, 1)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for code in v.chunks(6) {
            for (ch, x) in code.iter().enumerate() {
                assert!((-1.0..=1.0).contains(x));
                assert!(fsq().grid(ch).iter().any(|g| (g - x).abs() < 1e-6), "{x} off channel {ch}'s grid");
            }
        }
        // The 8-level channels reach both ends of their grid: -1 and 0.75.
        let big = Tensor::new(&[[-50f32, 50., 0., 0., 0., 0.]], &Device::Cpu).unwrap();
        let q = fsq().quantize(&big, 1, false).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(&q[0][..2], &[-1.0, 0.75]);
    }

    #[test]
    fn snapping_codes_changes_nothing() {
        let z = Tensor::randn(0f32, 2f32, (4, 6, 7), &Device::Cpu).unwrap();
        let q = fsq().quantize(&z, 1, false).unwrap();
        let again = fsq().snap(&q, 1).unwrap();
        let diff = (q - again).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0);
    }

    #[test]
    fn index_code_round_trip_is_exact() {
        let f = fsq();
        assert_eq!(f.codebook_size(), 64_000);
        let all: Vec<u32> = (0..64_000).collect();
        let codes = f.indices_to_codes(&all);
        assert_eq!(f.codes_to_indices(&codes), all);
        assert!(codes.iter().all(|c| (-1.0..=1.0).contains(c)));
    }

    #[test]
    fn straight_through_rounding_keeps_gradients() {
        let z = candle_core::Var::new(&[[0.3f32, -0.2, 0.1, 0.4, -0.4, 0.05]], &Device::Cpu).unwrap();
        let q = fsq().quantize(z.as_tensor(), 1, true).unwrap();
        let grads = q.sum_all().unwrap().backward().unwrap();
        let g = grads.get(&z).unwrap().to_vec2::<f32>().unwrap();
        assert!(g[0].iter().all(|v| *v > 0.0), "{g:?}");
    }
}
