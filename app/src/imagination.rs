//! What a policy imagines along a recorded episode, beside what happened:
//! `foresight dataset rrd --policy DIR` logs, every few frames, the decoded
//! imagined future frames, the real frames at the same times and their PSNR.

use std::path::Path;

use anyhow::Context;
use candle_core::Tensor;
use foresight_core::policy::preprocess::resize_rgb;
use foresight_core::policy::{Noise, Observation, Policy};
use foresight_core::tokenizer::imagine::{check_compatible, current_codes, imagined_frames};
use foresight_core::tokenizer::metrics::psnr_from_mse;
use foresight_core::tokenizer::patching::{frames_to_tensor, tensor_to_frames};
use foresight_data::Episode;

use crate::rrd::RrdLog;

/// Logs the imagination at every `every`-th frame; returns the mean PSNR.
pub fn replay(log: &RrdLog, e: &Episode, policy_dir: &Path, tokenizer_dir: &Path, every: usize) -> anyhow::Result<f64> {
    let dev = crate::nodes::policy::device();
    let policy = Policy::load(policy_dir, &dev).with_context(|| format!("policy {}", policy_dir.display()))?;
    let tok = foresight_core::tokenizer::load(tokenizer_dir, &dev)
        .with_context(|| format!("tokenizer {}", tokenizer_dir.display()))?;
    let c = &policy.config;
    check_compatible(&tok, c).map_err(|m| anyhow::anyhow!("{}: {m}", tokenizer_dir.display()))?;
    let (h, w) = c.video_size();
    let camera = |name: &str| {
        e.images.iter().find(|i| i.camera == name).with_context(|| format!("the episode has no camera `{name}`"))
    };
    let resized = |name: &str, t: usize| -> anyhow::Result<Vec<u8>> {
        let cam = camera(name)?;
        Ok(resize_rgb(&cam.frames[t], cam.height as usize, cam.width as usize, h, w))
    };
    let stride = c.video.frame_stride;
    let mut psnrs = Vec::new();
    for t in (0..e.len()).step_by(every) {
        let mut images = Vec::new();
        crate::policy_tools::push_episode_images(c, e, t, &mut images)?;
        let obs = Observation {
            images: Tensor::from_vec(images, (1, c.cameras.len(), 3, c.image_height, c.image_width), &dev)?,
            qpos: Tensor::from_slice(&e.states[t], (1, c.state_dim), &dev)?,
        };
        let p = policy.imagine(&obs, &Noise::default())?;
        let tokens = p.tokens.context("the policy returned no video tokens")?.squeeze(0)?;
        let current = current_codes(&tok, &resized(&c.video_camera, t)?, h, w)?;
        let imagined = imagined_frames(&tok, &current, &tokens, c.video.patch, c.patch_grid())?;
        // The real frames at the imagined times, while the episode lasts.
        let n = imagined.dim(0)?;
        let future: Vec<usize> = (1..=n).map(|i| t + i * stride).filter(|&i| i < e.len()).collect();
        let imagined_rgb = tensor_to_frames(&imagined)?;
        let t_ns = (e.timestamps[t] * 1e9) as u64;
        let refs: Vec<&[u8]> = imagined_rgb.iter().map(|f| f.as_slice()).collect();
        log.strip("policy/imagined", t_ns, w, h, &refs)?;
        if future.is_empty() {
            continue;
        }
        let real: Vec<Vec<u8>> = future.iter().map(|&i| resized(&c.video_camera, i)).collect::<anyhow::Result<_>>()?;
        let real_refs: Vec<&[u8]> = real.iter().map(|f| f.as_slice()).collect();
        log.strip("policy/real_future", t_ns, w, h, &real_refs)?;
        let real_t = frames_to_tensor(&real_refs, h, w, &dev)?.squeeze(0)?;
        let mse = (imagined.narrow(0, 0, future.len())?.clamp(-1f32, 1f32)? - real_t)?.sqr()?.mean_all()?;
        let psnr = psnr_from_mse(mse.to_scalar::<f32>()? as f64);
        log.scalar("policy/imagined_psnr_db", t_ns, psnr)?;
        psnrs.push(psnr);
    }
    Ok(psnrs.iter().sum::<f64>() / psnrs.len().max(1) as f64)
}
