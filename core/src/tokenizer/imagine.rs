//! From the policy's predicted video tokens to imagined frames: un-patchify,
//! snap to the FSQ grid, prepend the current frame's codes (the first latent
//! depends on that frame alone) and run the decoder.

use candle_core::{Result, Tensor};

use super::model::VideoTokenizer;
use super::patching::{frames_to_tensor, patchify, unpatchify};
use crate::policy::PolicyConfig;

/// A tokenizer that cannot decode what a policy predicts: the codes'
/// (temporal compression, spatial compression, channels) of each.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "the policy predicts codes of a {}×{}×{} tokenizer with {} channels; this tokenizer is {}×{}×{} with {}",
    policy.0, policy.1, policy.1, policy.2, tokenizer.0, tokenizer.1, tokenizer.1, tokenizer.2
)]
pub struct Incompatible {
    pub policy: (usize, usize, usize),
    pub tokenizer: (usize, usize, usize),
}

/// Whether `tokenizer` decodes what a policy with `policy` predicts.
pub fn check_compatible(tokenizer: &VideoTokenizer, policy: &PolicyConfig) -> std::result::Result<(), Incompatible> {
    let (t, v) = (&tokenizer.config, &policy.video);
    let tokenizer = (t.temporal_compression, t.spatial_compression, t.embedding_dim());
    let policy = (v.temporal_compression, v.spatial_compression, v.latent_channels);
    if tokenizer != policy {
        return Err(Incompatible { policy, tokenizer });
    }
    Ok(())
}

/// The current frame's codes, `[1, 1, C, h, w]`.
pub fn current_codes(tok: &VideoTokenizer, rgb: &[u8], height: usize, width: usize) -> Result<Tensor> {
    tok.encode(&frames_to_tensor(&[rgb], height, width, tok.device())?)
}

/// Imagined frames `[4·L, 3, H, W]` in [-1, 1] for the policy's `tokens`
/// (`[L · rows · columns, C·p·p]`) following the current frame's `current` codes.
pub fn imagined_frames(
    tok: &VideoTokenizer,
    current: &Tensor,
    tokens: &Tensor,
    patch: usize,
    grid: (usize, usize),
) -> Result<Tensor> {
    let channels = tok.fsq.dim();
    let future = unpatchify(tokens, channels, patch, grid)?;
    let future = tok.fsq.snap(&future, 1)?.unsqueeze(0)?;
    let codes = Tensor::cat(&[current.clone(), future], 1)?;
    let frames = tok.decode(&codes)?.squeeze(0)?;
    let n = frames.dim(0)?;
    frames.narrow(0, 1, n - 1)
}

/// The policy's token targets for one clip's codes `[1, 1 + L, C, h, w]`:
/// the future latents, patchified.
pub fn future_tokens(codes: &Tensor, patch: usize) -> Result<Tensor> {
    let latents = codes.dim(1)? - 1;
    patchify(&codes.squeeze(0)?.narrow(0, 1, latents)?, patch)
}
