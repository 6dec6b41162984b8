//! Tokenizer shapes. The field names and meanings follow Cosmos-Tokenizer's
//! network config, so the `dv4x8x8` preset builds exactly the module tree of
//! the public `Cosmos-0.1-Tokenizer-DV4x8x8` checkpoint.

use serde::{Deserialize, Serialize};

use crate::weights::FieldError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenizerConfig {
    pub preset: String,
    pub in_channels: usize,
    /// Base width; level i has `channels · channels_mult[i]`.
    pub channels: usize,
    pub channels_mult: Vec<usize>,
    pub num_res_blocks: usize,
    /// Levels whose nominal resolution (from `resolution`) is listed get
    /// attention blocks; the middle blocks always have them.
    pub attn_resolutions: Vec<usize>,
    pub resolution: usize,
    /// Haar wavelet patching, in time and space.
    pub patch_size: usize,
    pub z_channels: usize,
    /// FSQ levels; their count is the latent channel count (`embedding_dim`).
    pub levels: Vec<u32>,
    pub spatial_compression: usize,
    pub temporal_compression: usize,
}

impl TokenizerConfig {
    pub const PRESETS: [&'static str; 3] = ["dv4x8x8", "small", "tiny"];

    pub fn preset(name: &str) -> Option<Self> {
        let dv = Self {
            preset: "dv4x8x8".into(),
            in_channels: 3,
            channels: 128,
            channels_mult: vec![2, 4, 4],
            num_res_blocks: 2,
            attn_resolutions: vec![32],
            resolution: 1024,
            patch_size: 4,
            z_channels: 16,
            levels: vec![8, 8, 8, 5, 5, 5],
            spatial_compression: 8,
            temporal_compression: 4,
        };
        Some(match name {
            "dv4x8x8" => dv,
            // Trains on the CPU here: the same tree, narrower and shallower.
            "small" => Self { preset: "small".into(), channels: 16, num_res_blocks: 1, ..dv },
            // For tests: a few thousand parameters.
            "tiny" => Self {
                preset: "tiny".into(),
                channels: 4,
                channels_mult: vec![1, 2, 2],
                num_res_blocks: 1,
                z_channels: 8,
                ..dv
            },
            _ => return None,
        })
    }

    /// Latent channels (one per FSQ level).
    pub fn embedding_dim(&self) -> usize {
        self.levels.len()
    }

    pub fn num_resolutions(&self) -> usize {
        self.channels_mult.len()
    }

    fn log2(n: usize) -> usize {
        n.trailing_zeros() as usize
    }

    /// Down-sampling stages after the patcher (space, time).
    pub fn spatial_downs(&self) -> usize {
        Self::log2(self.spatial_compression) - Self::log2(self.patch_size)
    }

    pub fn temporal_downs(&self) -> usize {
        Self::log2(self.temporal_compression).saturating_sub(Self::log2(self.patch_size))
    }

    /// Encoder level `i` down-samples (space, time) after its blocks.
    pub fn encoder_down(&self, level: usize) -> Option<(bool, bool)> {
        (level + 1 < self.num_resolutions()).then(|| (level < self.spatial_downs(), level < self.temporal_downs()))
    }

    /// Decoder level `i` up-samples (space, time) after its blocks (Cosmos's
    /// non-legacy rule: time goes up from the second-lowest level on).
    pub fn decoder_up(&self, level: usize) -> Option<(bool, bool)> {
        if level == 0 {
            return None;
        }
        let reverse = self.num_resolutions() - level - 1;
        let (s, t) = (self.spatial_downs(), self.temporal_downs());
        let temporal = 0 < reverse && reverse < t + 1;
        let spatial = temporal || (reverse < s && s > t);
        Some((spatial, temporal))
    }

    /// Nominal resolution of encoder level `i` (decides attention).
    pub fn level_resolution(&self, level: usize) -> usize {
        (self.resolution / self.patch_size) >> level
    }

    pub fn level_has_attention(&self, level: usize) -> bool {
        self.attn_resolutions.contains(&self.level_resolution(level))
    }

    /// Frames in → latent frames out: 1 + T·k → 1 + k.
    pub fn latent_frames(&self, frames: usize) -> Option<usize> {
        let t = self.temporal_compression;
        (frames >= 1 && (frames - 1).is_multiple_of(t)).then(|| 1 + (frames - 1) / t)
    }

    pub fn frames_for_latents(&self, latents: usize) -> usize {
        1 + (latents.max(1) - 1) * self.temporal_compression
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        let err = |field: &str, why: String| Err(FieldError::new(field, why));
        let pow2 = |n: usize| n.is_power_of_two();
        if self.levels.is_empty() || self.levels.iter().any(|&l| l < 2) {
            return err("levels", "every FSQ level must be at least 2".into());
        }
        if self.channels == 0 || self.channels_mult.is_empty() || self.channels_mult.contains(&0) {
            return err("channels_mult", "widths must be positive and at least one level given".into());
        }
        for (field, n) in [
            ("patch_size", self.patch_size),
            ("spatial_compression", self.spatial_compression),
            ("temporal_compression", self.temporal_compression),
        ] {
            if !pow2(n) {
                return err(field, format!("{n} is not a power of two"));
            }
        }
        if self.spatial_compression < self.patch_size {
            return err("spatial_compression", "must be at least patch_size".into());
        }
        if self.temporal_compression < self.patch_size && self.temporal_compression != 1 {
            return err("temporal_compression", "must be 1 or at least patch_size".into());
        }
        if self.spatial_downs() > self.num_resolutions() || self.temporal_downs() > self.num_resolutions() {
            return err("channels_mult", format!("{} levels cannot down-sample that often", self.num_resolutions()));
        }
        if self.in_channels == 0 || self.z_channels == 0 || self.num_res_blocks == 0 {
            return err("z_channels", "in_channels, z_channels and num_res_blocks must be positive".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dv4x8x8_samples_like_the_public_model() {
        let c = TokenizerConfig::preset("dv4x8x8").unwrap();
        c.validate().unwrap();
        assert_eq!((c.spatial_downs(), c.temporal_downs()), (1, 0));
        assert_eq!(c.encoder_down(0), Some((true, false)));
        assert_eq!(c.encoder_down(1), Some((false, false)));
        assert_eq!(c.encoder_down(2), None);
        assert_eq!(c.decoder_up(2), Some((true, false)));
        assert_eq!(c.decoder_up(1), Some((false, false)));
        assert_eq!(c.decoder_up(0), None);
        assert!((0..3).all(|l| !c.level_has_attention(l)));
        assert_eq!(c.latent_frames(9), Some(3));
        assert_eq!(c.latent_frames(8), None);
        assert_eq!(c.frames_for_latents(3), 9);
    }

    #[test]
    fn every_preset_is_valid() {
        for name in TokenizerConfig::PRESETS {
            TokenizerConfig::preset(name).unwrap().validate().unwrap();
        }
        let mut c = TokenizerConfig::preset("small").unwrap();
        c.spatial_compression = 6;
        assert_eq!(c.validate().unwrap_err().field, "spatial_compression");
    }
}
