//! Two kinds of patching:
//! - the tokenizer's 3-D Haar wavelet patcher (a lossless, orthogonal change
//!   of basis: every 2×2×2 block of (time, row, column) becomes 8 bands), and
//! - the policy's 5×5 patchify of latent frames into video tokens.
//!
//! Tensors are `[batch, time, channels, height, width]`.

use candle_core::{Device, Result, Tensor};

/// `sign[i][band]` for the 8 samples `i = (t, y, x)` of a 2×2×2 block and
/// the 8 bands `band = (bt, by, bx)` (bits: 4·t + 2·y + x); a high band takes
/// the even sample minus the odd one.
fn haar_signs() -> [[f32; 8]; 8] {
    let mut s = [[0f32; 8]; 8];
    for (i, row) in s.iter_mut().enumerate() {
        for (band, v) in row.iter_mut().enumerate() {
            let odd_high = (i & band).count_ones();
            *v = if odd_high % 2 == 0 { 1.0 } else { -1.0 };
        }
    }
    s
}

/// One level: `[B, T, C, H, W]` → `[B, T/2, 8·C, H/2, W/2]`, band-major
/// channels (`band · C + c`), each band the signed mean of its 8 samples.
fn haar_level(x: &Tensor) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let (t2, h2, w2) = (t / 2, h / 2, w / 2);
    let signs: Vec<f32> = haar_signs().iter().flatten().map(|s| s / 8.0).collect();
    let m = Tensor::from_vec(signs, (8, 8), x.device())?.to_dtype(x.dtype())?;
    // [B, T2, 2, C, H2, 2, W2, 2] → [B, T2, C, H2, W2, 2t, 2y, 2x]
    let blocks = x.reshape(vec![b, t2, 2, c, h2, 2, w2, 2])?.permute(vec![0, 1, 3, 4, 6, 2, 5, 7])?;
    let bands = blocks.reshape((b * t2 * c * h2 * w2, 8))?.matmul(&m)?;
    // [B, T2, C, H2, W2, band] → [B, T2, band, C, H2, W2]
    bands.reshape(vec![b, t2, c, h2, w2, 8])?.permute(vec![0, 1, 5, 2, 3, 4])?.reshape((b, t2, 8 * c, h2, w2))
}

fn inverse_haar_level(x: &Tensor) -> Result<Tensor> {
    let (b, t2, c8, h2, w2) = x.dims5()?;
    let c = c8 / 8;
    let signs: Vec<f32> = {
        let s = haar_signs();
        (0..8).flat_map(|band| (0..8).map(move |i| s[i][band])).collect()
    };
    let m = Tensor::from_vec(signs, (8, 8), x.device())?.to_dtype(x.dtype())?;
    let bands = x.reshape(vec![b, t2, 8, c, h2, w2])?.permute(vec![0, 1, 3, 4, 5, 2])?;
    let samples = bands.reshape((b * t2 * c * h2 * w2, 8))?.matmul(&m)?;
    // [B, T2, C, H2, W2, 2t, 2y, 2x] → [B, T2, 2t, C, H2, 2y, W2, 2x]
    samples.reshape(vec![b, t2, c, h2, w2, 2, 2, 2])?.permute(vec![0, 1, 5, 2, 3, 6, 4, 7])?.reshape((
        b,
        2 * t2,
        c,
        2 * h2,
        2 * w2,
    ))
}

/// Cosmos's `Patcher3D` with the Haar wavelet: the first frame is repeated
/// `patch` times (so 1 + p·k frames become p·(k+1)), then log2(p) levels.
pub fn haar_patch(x: &Tensor, patch: usize) -> Result<Tensor> {
    let (_, t, _, h, w) = x.dims5()?;
    if h % patch != 0 || w % patch != 0 {
        candle_core::bail!("frames of {h}×{w} do not split into {patch}×{patch} patches");
    }
    let first = x.narrow(1, 0, 1)?;
    let mut parts = vec![first; patch];
    if t > 1 {
        parts.push(x.narrow(1, 1, t - 1)?);
    }
    let mut x = Tensor::cat(&parts, 1)?;
    for _ in 0..patch.trailing_zeros() {
        x = haar_level(&x)?;
    }
    Ok(x)
}

/// The exact inverse of [`haar_patch`] (the repeated first frames dropped).
pub fn haar_unpatch(x: &Tensor, patch: usize) -> Result<Tensor> {
    let mut x = x.clone();
    for _ in 0..patch.trailing_zeros() {
        x = inverse_haar_level(&x)?;
    }
    let t = x.dim(1)?;
    x.narrow(1, patch - 1, t - (patch - 1))
}

/// Latent frames `[T, C, h, w]` → video tokens `[T · (h/p) · (w/p), C·p·p]`:
/// latent-frame major, then patch rows, then columns; values `(c, py, px)`.
pub fn patchify(latents: &Tensor, p: usize) -> Result<Tensor> {
    let (t, c, h, w) = latents.dims4()?;
    if h % p != 0 || w % p != 0 {
        candle_core::bail!("a {h}×{w} latent grid does not split into {p}×{p} patches");
    }
    let (gh, gw) = (h / p, w / p);
    latents.reshape(vec![t, c, gh, p, gw, p])?.permute(vec![0, 2, 4, 1, 3, 5])?.reshape((t * gh * gw, c * p * p))
}

/// The exact inverse of [`patchify`] for a `grid` of (rows, columns) patches.
pub fn unpatchify(tokens: &Tensor, channels: usize, p: usize, grid: (usize, usize)) -> Result<Tensor> {
    let (n, dim) = tokens.dims2()?;
    let (gh, gw) = grid;
    if dim != channels * p * p || n % (gh * gw) != 0 {
        candle_core::bail!("{n} tokens of {dim} values are not whole {gh}×{gw} grids of {channels}×{p}×{p} patches");
    }
    let t = n / (gh * gw);
    tokens.reshape(vec![t, gh, gw, channels, p, p])?.permute(vec![0, 3, 1, 4, 2, 5])?.reshape((
        t,
        channels,
        gh * p,
        gw * p,
    ))
}

/// Frames as `[1, T, 3, H, W]` in [-1, 1] from interleaved RGB8 images.
pub fn frames_to_tensor(frames: &[&[u8]], height: usize, width: usize, device: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(frames.len() * 3 * height * width);
    for f in frames {
        if f.len() != height * width * 3 {
            candle_core::bail!("a frame has {} bytes, {height}×{width} RGB needs {}", f.len(), height * width * 3);
        }
        for ch in 0..3 {
            data.extend(f.iter().skip(ch).step_by(3).map(|&v| v as f32 / 127.5 - 1.0));
        }
    }
    Tensor::from_vec(data, (1, frames.len(), 3, height, width), device)
}

/// `[T, 3, H, W]` in [-1, 1] → one interleaved RGB8 image per frame.
pub fn tensor_to_frames(x: &Tensor) -> Result<Vec<Vec<u8>>> {
    let (t, c, h, w) = x.dims4()?;
    let x = ((x.clamp(-1f32, 1f32)? + 1.0)? * 127.5)?.permute((0, 2, 3, 1))?.contiguous()?;
    let v = x.flatten_all()?.to_vec1::<f32>()?;
    Ok((0..t).map(|i| v[i * h * w * c..(i + 1) * h * w * c].iter().map(|p| p.round() as u8).collect()).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_diff;

    fn random(shape: &[usize]) -> Tensor {
        Tensor::randn(0f32, 1f32, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn haar_patch_shapes_and_exact_inverse() {
        let x = random(&[2, 9, 3, 16, 24]);
        let p = haar_patch(&x, 4).unwrap();
        assert_eq!(p.dims(), &[2, 3, 192, 4, 6]);
        let back = haar_unpatch(&p, 4).unwrap();
        assert_eq!(back.dims(), x.dims());
        assert!(max_diff(&back, &x) < 1e-5);
    }

    #[test]
    fn lowest_band_is_the_block_mean_and_energy_is_kept() {
        let x = random(&[1, 2, 1, 2, 2]);
        let p = haar_level(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((p[0] - v.iter().sum::<f32>() / 8.0).abs() < 1e-6);
        // Band (t=1, y=0, x=0): first frame minus second.
        let want = (v[..4].iter().sum::<f32>() - v[4..].iter().sum::<f32>()) / 8.0;
        assert!((p[4] - want).abs() < 1e-6);
        let energy = |s: &[f32]| s.iter().map(|a| a * a).sum::<f32>();
        assert!((energy(&p) * 8.0 - energy(&v)).abs() < 1e-4);
    }

    #[test]
    fn first_frame_patch_sees_only_the_first_frame() {
        let x = random(&[1, 5, 3, 8, 8]);
        let changed =
            Tensor::cat(&[x.narrow(1, 0, 1).unwrap(), (x.narrow(1, 1, 4).unwrap() + 1.0).unwrap()], 1).unwrap();
        let a = haar_patch(&x, 4).unwrap();
        let b = haar_patch(&changed, 4).unwrap();
        assert!(max_diff(&a.narrow(1, 0, 1).unwrap(), &b.narrow(1, 0, 1).unwrap()) < 1e-6);
        assert!(max_diff(&a.narrow(1, 1, 1).unwrap(), &b.narrow(1, 1, 1).unwrap()) > 0.1);
    }

    #[test]
    fn patchify_aloha_latents_into_384_tokens_and_back() {
        let latents = random(&[2, 6, 60, 80]);
        let tokens = patchify(&latents, 5).unwrap();
        assert_eq!(tokens.dims(), &[384, 150]);
        let back = unpatchify(&tokens, 6, 5, (12, 16)).unwrap();
        assert_eq!(max_diff(&back, &latents), 0.0);
        // Token 17 is row 1, column 1 of the first latent; value 26 is (c 1, y 0, x 1).
        let want = latents.get(0).unwrap().get(1).unwrap().get(5).unwrap().get(6).unwrap();
        let got = tokens.get(17).unwrap().get(26).unwrap();
        assert_eq!(want.to_scalar::<f32>().unwrap(), got.to_scalar::<f32>().unwrap());
        assert!(unpatchify(&tokens, 6, 5, (7, 16)).is_err());
    }

    #[test]
    fn rgb_frames_round_trip() {
        let frame: Vec<u8> = (0..4 * 6 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let t = frames_to_tensor(&[&frame], 4, 6, &Device::Cpu).unwrap();
        let back = tensor_to_frames(&t.squeeze(0).unwrap()).unwrap();
        assert_eq!(back[0], frame);
    }
}
