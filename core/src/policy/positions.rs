//! Fixed (non-learned) encodings: DETR's normalised 2-D sine positions of the
//! image tokens, the spatio-temporal positions of the video tokens and the
//! sinusoid of the diffusion step.

use candle_core::{Device, Result, Tensor};

use super::config::TimestepEmbedding;

/// DETR's `PositionEmbeddingSine(d/2, normalize=True)` over an `h × w` map:
/// `[h·w, d]`, rows in row-major order, channels `[y features, x features]`.
pub fn sine_2d(h: usize, w: usize, d: usize, device: &Device) -> Result<Tensor> {
    let feats = d / 2;
    let scale = 2.0 * std::f64::consts::PI;
    let eps = 1e-6;
    let dim_t: Vec<f64> = (0..feats).map(|j| 10000f64.powf((2 * (j / 2)) as f64 / feats as f64)).collect();
    let encode = |pos: f64, out: &mut Vec<f32>| {
        for (j, t) in dim_t.iter().enumerate() {
            let a = pos / t;
            out.push(if j % 2 == 0 { a.sin() } else { a.cos() } as f32);
        }
    };
    let mut data = Vec::with_capacity(h * w * d);
    for y in 0..h {
        for x in 0..w {
            // Cumulative sums of a mask of ones: 1-based, divided by the last.
            encode((y + 1) as f64 / (h as f64 + eps) * scale, &mut data);
            encode((x + 1) as f64 / (w as f64 + eps) * scale, &mut data);
        }
    }
    Tensor::from_vec(data, (h * w, d), device)
}

/// Positions of the video tokens, rows in (t, h, w) order: channels
/// `[0, d/4)` `sin(h·ω_k)`, `[d/4, d/2)` `cos(w·ω_k)` with
/// `ω_k = exp(−2k·ln 10⁴/(d/2))`, `[d/2, d)` the sinusoid table of t.
pub fn video_tokens(frames: usize, h: usize, w: usize, d: usize, device: &Device) -> Result<Tensor> {
    let quarter = d / 4;
    let half = d / 2;
    let omega: Vec<f64> = (0..quarter).map(|k| (-2.0 * k as f64 * 10000f64.ln() / half as f64).exp()).collect();
    let mut data = Vec::with_capacity(frames * h * w * d);
    for t in 0..frames {
        for y in 0..h {
            for x in 0..w {
                data.extend(omega.iter().map(|o| (y as f64 * o).sin() as f32));
                data.extend(omega.iter().map(|o| (x as f64 * o).cos() as f32));
                for j in 0..half {
                    let a = t as f64 / 10000f64.powf((2 * (j / 2)) as f64 / half as f64);
                    data.push(if j % 2 == 0 { a.sin() } else { a.cos() } as f32);
                }
            }
        }
    }
    Tensor::from_vec(data, (frames * h * w, d), device)
}

/// `[sin(k·f), cos(k·f)]` with `f_j = exp(−ln 10⁴ · j / divisor)`: `[B, d]`.
pub fn timestep(steps: &[usize], d: usize, kind: TimestepEmbedding, device: &Device) -> Result<Tensor> {
    let half = d / 2;
    let divisor = match kind {
        TimestepEmbedding::Standard => half as f64,
        TimestepEmbedding::Official => (half - 1) as f64,
    };
    let mut data = Vec::with_capacity(steps.len() * d);
    for &k in steps {
        let f = |j: usize| (-(10000f64.ln()) * j as f64 / divisor).exp();
        data.extend((0..half).map(|j| (k as f64 * f(j)).sin() as f32));
        data.extend((0..half).map(|j| (k as f64 * f(j)).cos() as f32));
    }
    Tensor::from_vec(data, (steps.len(), d), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sine_2d_matches_detr_at_corners() {
        let p = sine_2d(3, 4, 8, &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
        let s = 2.0 * std::f64::consts::PI;
        // Row 0, column 0: y = 1/3·2π, x = 1/4·2π; channel 0 is sin(y), 1 cos(y), 4 sin(x).
        assert!((p[0][0] as f64 - (s / (3.0 + 1e-6)).sin()).abs() < 1e-6);
        assert!((p[0][1] as f64 - (s / (3.0 + 1e-6)).cos()).abs() < 1e-6);
        assert!((p[0][4] as f64 - (s / (4.0 + 1e-6)).sin()).abs() < 1e-6);
        // Channel 2 divides by 10⁴^(2/4).
        assert!((p[0][2] as f64 - (s / (3.0 + 1e-6) / 100.0).sin()).abs() < 1e-6);
        // Last row, last column: both at 2π.
        assert!(p[11][0].abs() < 1e-5 && (p[11][4]).abs() < 1e-5);
    }

    #[test]
    fn timestep_divisors_differ_only_in_frequency() {
        let a = timestep(&[7], 8, TimestepEmbedding::Standard, &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
        let b = timestep(&[7], 8, TimestepEmbedding::Official, &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
        // j = 0 is frequency 1 in both.
        assert!((a[0][0] - 7f32.sin()).abs() < 1e-6 && (b[0][0] - 7f32.sin()).abs() < 1e-6);
        // j = 3 with divisor 3 (official) is frequency 1e-4.
        assert!((b[0][3] as f64 - (7e-4f64).sin()).abs() < 1e-7);
        assert!((a[0][3] as f64 - (7.0 * (-(10000f64.ln()) * 0.75).exp()).sin()).abs() < 1e-7);
    }

    #[test]
    fn video_positions_follow_t_h_w_order() {
        let p = video_tokens(2, 2, 3, 16, &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(p.len(), 12);
        // Row 4 is t=0, h=1, w=1: channel 0 sin(1·ω_0) = sin 1, channel 4 cos(1).
        assert!((p[4][0] - 1f32.sin()).abs() < 1e-6 && (p[4][4] - 1f32.cos()).abs() < 1e-6);
        // Row 6 is t=1, h=0, w=0: channel 8 sin(1), channel 9 cos(1).
        assert!((p[6][8] - 1f32.sin()).abs() < 1e-6 && (p[6][9] - 1f32.cos()).abs() < 1e-6);
    }
}
