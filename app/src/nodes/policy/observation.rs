//! The policy node's observation: camera frames at the policy's (and its
//! video tokens') size, and the request the inference thread answers.

use std::borrow::Cow;

use foresight_core::policy::preprocess::{resize_rgb, shifted_chw};
use foresight_core::policy::{AttentionMask, PolicyConfig};
use foresight_core::seeded;
use foresight_runtime::msg::FrameHeader;
use rand::rngs::StdRng;

use super::inference::{Request, Ticket};
use super::Arm;

/// The request for the observation now: the frames as the policy's input,
/// the followers' positions, and the noise the sampler starts from.
pub(super) fn observe(
    config: &PolicyConfig,
    frames: &[Option<Vec<u8>>],
    arms: &[Arm],
    decoding: bool,
    video_index: usize,
    rng: &mut StdRng,
    ticket: Ticket,
) -> Request {
    let (h, w) = (config.image_height, config.image_width);
    let mut images = Vec::with_capacity(frames.len() * 3 * h * w);
    for f in frames.iter().flatten() {
        shifted_chw(f, h, w, 0, 0, &mut images);
    }
    let qpos = arms.iter().flat_map(|a| a.latest.expect("observed").positions().to_vec()).collect();
    let action_noise = seeded::normal(rng, config.chunk * config.action_dim, 0.0, 1.0);
    let with_tokens = ticket.plan.imagine || policy_needs_video(config);
    let token_noise = with_tokens.then(|| seeded::normal(rng, config.video_tokens() * config.token_dim(), 0.0, 1.0));
    // The frame the decoded future starts from, when there is one.
    let video_frame = match decoding && with_tokens {
        true => frames.get(video_index).and_then(|f| f.as_ref()).map(|f| to_video_size(config, f).into_owned()),
        false => None,
    };
    Request { images, qpos, video_frame, action_noise, token_noise, ticket }
}

/// Full attention lets the actions see the video tokens: every chunk denoises both.
fn policy_needs_video(c: &PolicyConfig) -> bool {
    c.attention == AttentionMask::Full
}

/// An observation-sized frame at the video tokens' size (borrowed when they are the same).
pub(super) fn to_video_size<'a>(config: &PolicyConfig, rgb: &'a [u8]) -> Cow<'a, [u8]> {
    let (h, w) = config.video_size();
    match (h, w) == (config.image_height, config.image_width) {
        true => Cow::Borrowed(rgb),
        false => Cow::Owned(resize_rgb(rgb, config.image_height, config.image_width, h, w)),
    }
}

/// A camera frame (rows `stride` bytes apart) as packed RGB at the policy's size.
pub(super) fn to_policy_rgb(bytes: &[u8], h: &FrameHeader, to_h: usize, to_w: usize) -> Vec<u8> {
    let (w, rows, stride) = (h.width as usize, h.height as usize, h.stride as usize);
    let mut packed = Vec::with_capacity(w * rows * 3);
    for y in 0..rows {
        packed.extend_from_slice(&bytes[y * stride..y * stride + w * 3]);
    }
    resize_rgb(&packed, rows, w, to_h, to_w)
}
