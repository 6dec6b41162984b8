//! Self-attention masks of the decoder; queries are the chunk's actions
//! followed by the video tokens (POLICY.md's table). `true` = may attend.

use candle_core::{Device, Result, Tensor};

use super::config::{AttentionMask, PolicyConfig};

/// Which query may attend to which key: `[queries × queries]`, row-major.
pub fn allowed(config: &PolicyConfig, with_video: bool) -> Vec<bool> {
    let a = config.chunk;
    let v = if with_video { config.video_tokens() } else { 0 };
    let per_latent = config.tokens_per_latent_frame();
    let latents = config.latent_frames();
    let prior = config.video.predict_frames.min(a);
    let n = a + v;
    let mut m = vec![false; n * n];
    for q in 0..n {
        for k in 0..n {
            let (q_video, k_video) = (q >= a, k >= a);
            m[q * n + k] = match (config.attention, q_video, k_video) {
                (AttentionMask::Full, _, _) => true,
                (_, false, false) => true,
                (_, false, true) => false,
                (AttentionMask::Decoupled, true, k_video) => k_video,
                (AttentionMask::Unidirectional, true, true) => true,
                (AttentionMask::Unidirectional, true, false) => k < prior,
                (AttentionMask::Causal, true, k_video) => {
                    // Latent frame t (1-based) of this query.
                    let t = (q - a) / per_latent + 1;
                    if k_video {
                        (k - a) / per_latent < t
                    } else {
                        k < t * a / latents
                    }
                }
            };
        }
    }
    m
}

/// Additive mask `[B, 1, Q, Q]` (0 or a large negative) combining the
/// variant with padded actions (masked as keys), or `None` when everything
/// is visible.
pub fn additive(
    config: &PolicyConfig,
    with_video: bool,
    action_pad: Option<&[Vec<bool>]>,
    device: &Device,
) -> Result<Option<Tensor>> {
    let base = allowed(config, with_video);
    let n = (base.len() as f64).sqrt() as usize;
    let any_pad = action_pad.is_some_and(|p| p.iter().any(|row| row.iter().any(|&x| x)));
    if base.iter().all(|&x| x) && !any_pad {
        return Ok(None);
    }
    let rows: Vec<&[bool]> = match action_pad {
        Some(p) if any_pad => p.iter().map(|r| r.as_slice()).collect(),
        _ => vec![&[]],
    };
    let mut data = Vec::with_capacity(rows.len() * n * n);
    for pad in &rows {
        for q in 0..n {
            for k in 0..n {
                let padded = k < config.chunk && pad.get(k).copied().unwrap_or(false);
                data.push(if base[q * n + k] && !padded { 0f32 } else { -1e9 });
            }
        }
    }
    Tensor::from_vec(data, (rows.len(), 1, n, n), device).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(mask: AttentionMask) -> PolicyConfig {
        let mut c = PolicyConfig::preset("tiny").unwrap();
        // 20 actions, 2 latent frames of 6 tokens, prior = 10 actions.
        c.chunk = 20;
        c.video.predict_frames = 40;
        c.attention = mask;
        c
    }

    #[test]
    fn variants_follow_the_table() {
        let at = |c: &PolicyConfig, q: usize, k: usize| {
            let n = c.chunk + c.video_tokens();
            allowed(c, true)[q * n + k]
        };
        let full = small(AttentionMask::Full);
        assert!(at(&full, 0, 25) && at(&full, 25, 0));
        for m in [AttentionMask::Decoupled, AttentionMask::Unidirectional, AttentionMask::Causal] {
            let c = small(m);
            // Actions never see video.
            assert!((0..20).all(|q| (20..32).all(|k| !at(&c, q, k))), "{m:?}");
            assert!(at(&c, 3, 19));
        }
        let d = small(AttentionMask::Decoupled);
        assert!(!at(&d, 25, 0) && at(&d, 25, 31));
        let u = small(AttentionMask::Unidirectional);
        assert_eq!(small(AttentionMask::Unidirectional).video.predict_frames.min(20), 20);
        assert!(at(&u, 25, 19) && at(&u, 20, 31));
        let mut u2 = small(AttentionMask::Unidirectional);
        u2.video.predict_frames = 20;
        u2.chunk = 30;
        let n = 30 + u2.video_tokens();
        let m = allowed(&u2, true);
        assert!(m[30 * n + 19] && !m[30 * n + 20], "video sees the prior 20 actions only");
        let c = small(AttentionMask::Causal);
        // First latent frame (tokens 20..26): its own video, actions 0..10.
        assert!(at(&c, 21, 25) && !at(&c, 21, 26) && at(&c, 21, 9) && !at(&c, 21, 10));
        // Second latent frame sees both frames and all actions.
        assert!(at(&c, 27, 20) && at(&c, 27, 19));
    }

    #[test]
    fn padded_actions_are_hidden_as_keys() {
        let c = small(AttentionMask::Full);
        let mut pad = vec![false; 20];
        pad[15..].iter_mut().for_each(|p| *p = true);
        let m = additive(&c, false, Some(&[pad]), &Device::Cpu).unwrap().unwrap();
        let m = m.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(m[0][14], 0.0);
        assert!(m[0][15] < -1e8 && m[19][19] < -1e8);
        assert!(additive(&c, true, None, &Device::Cpu).unwrap().is_none());
    }
}
