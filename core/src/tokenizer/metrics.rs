//! How alike two RGB8 frames are where the task happens. Whole-frame PSNR
//! of the ALOHA scene is dominated by the still table: a decoder that drops
//! the cube loses little of it. So a frame is also scored on its *moving*
//! pixels (where it differs from a reference: the held-out set's mean frame
//! for the tokenizer, the observed frame for imagination), and by how many
//! of the red cube's pixels are red again.

use serde::{Deserialize, Serialize};

/// A pixel moves when a channel differs from the reference by more than
/// this (an eighth of the range); about 7 % of a transfer-cube episode's.
pub const MOVING_THRESHOLD: u8 = 32;

/// The transfer-cube task's cube as the sim renders it (about 68 pixels of
/// a 240×320 frame, none of the table's or the arms').
pub fn is_red(p: &[u8]) -> bool {
    let (r, g, b) = (p[0] as i32, p[1] as i32, p[2] as i32);
    r >= 120 && r - g >= 60 && r - b >= 60
}

/// Squared errors and counts, summed over frames.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameScore {
    pub sq_err: f64,
    pub pixels: u64,
    pub moving_sq_err: f64,
    pub moving_pixels: u64,
    /// Red (cube) pixels in the true frames, and those red in the scored ones too.
    pub red: u64,
    pub red_kept: u64,
}

impl FrameScore {
    /// Scores `got` against the true frame `want`; `reference` decides which
    /// pixels move. All three are packed RGB8 of one size.
    pub fn add(&mut self, got: &[u8], want: &[u8], reference: &[u8]) {
        assert!(got.len() == want.len() && want.len() == reference.len() && want.len().is_multiple_of(3));
        for ((g, w), r) in got.chunks_exact(3).zip(want.chunks_exact(3)).zip(reference.chunks_exact(3)) {
            let err: f64 = g.iter().zip(w).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum();
            self.sq_err += err;
            self.pixels += 1;
            if w.iter().zip(r).any(|(a, b)| a.abs_diff(*b) > MOVING_THRESHOLD) {
                self.moving_sq_err += err;
                self.moving_pixels += 1;
            }
            if is_red(w) {
                self.red += 1;
                self.red_kept += is_red(g) as u64;
            }
        }
    }

    pub fn merge(&mut self, o: &FrameScore) {
        self.sq_err += o.sq_err;
        self.pixels += o.pixels;
        self.moving_sq_err += o.moving_sq_err;
        self.moving_pixels += o.moving_pixels;
        self.red += o.red;
        self.red_kept += o.red_kept;
    }

    /// Over every pixel, dB (255 peak).
    pub fn psnr_db(&self) -> f64 {
        psnr(self.sq_err, self.pixels)
    }

    /// Over the moving pixels; None when nothing moved.
    pub fn moving_psnr_db(&self) -> Option<f64> {
        (self.moving_pixels > 0).then(|| psnr(self.moving_sq_err, self.moving_pixels))
    }

    pub fn moving_fraction(&self) -> f64 {
        self.moving_pixels as f64 / self.pixels.max(1) as f64
    }

    /// The share of the cube's pixels that are red in the scored frames too.
    pub fn cube_kept(&self) -> Option<f64> {
        (self.red > 0).then(|| self.red_kept as f64 / self.red as f64)
    }
}

fn psnr(sq_err: f64, pixels: u64) -> f64 {
    let mse = (sq_err / (3 * pixels.max(1)) as f64).max(1e-10);
    10.0 * (255.0f64 * 255.0 / mse).log10()
}

/// The per-pixel mean of frames of one size (the mean-frame baseline).
pub fn mean_frame<'a>(frames: impl IntoIterator<Item = &'a [u8]>) -> Option<Vec<u8>> {
    let mut sum: Vec<f64> = Vec::new();
    let mut n = 0usize;
    for f in frames {
        if sum.is_empty() {
            sum = vec![0.0; f.len()];
        }
        if f.len() != sum.len() {
            continue;
        }
        sum.iter_mut().zip(f).for_each(|(s, v)| *s += *v as f64);
        n += 1;
    }
    (n > 0).then(|| sum.iter().map(|s| (s / n as f64).round() as u8).collect())
}

/// PSNR of images in [-1, 1], on the usual [0, 1] scale.
pub fn psnr_from_mse(mse_pm1: f64) -> f64 {
    let mse01 = (mse_pm1 / 4.0).max(1e-12);
    -10.0 * mse01.log10()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey 8×8 frame with a red 2×2 cube at (y, x).
    fn scene(y: usize, x: usize) -> Vec<u8> {
        let mut f = vec![100u8; 8 * 8 * 3];
        for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let p = ((y + dy) * 8 + x + dx) * 3;
            f[p..p + 3].copy_from_slice(&[230, 40, 40]);
        }
        f
    }

    #[test]
    fn a_decoder_that_drops_the_cube_scores_well_on_the_frame_and_badly_where_it_matters() {
        let want = scene(2, 2);
        let still = vec![100u8; want.len()];
        let mut s = FrameScore::default();
        s.add(&still, &want, &still);
        assert_eq!((s.red, s.red_kept), (4, 0));
        assert_eq!(s.cube_kept(), Some(0.0));
        assert_eq!(s.moving_pixels, 4, "the cube's pixels differ from the empty reference");
        let (whole, moving) = (s.psnr_db(), s.moving_psnr_db().unwrap());
        assert!(whole > moving + 10.0, "{whole} vs {moving}");
        // The exact frame: every cube pixel kept, error-free.
        let mut exact = FrameScore::default();
        exact.add(&want, &want, &still);
        assert_eq!(exact.cube_kept(), Some(1.0));
        assert!(exact.psnr_db() >= 100.0);
        // Merged, the counts add up.
        s.merge(&exact);
        assert_eq!((s.red, s.red_kept, s.pixels), (8, 4, 128));
    }

    #[test]
    fn nothing_moves_when_the_frame_is_its_reference() {
        let f = scene(0, 0);
        let mut s = FrameScore::default();
        s.add(&f, &f, &f);
        assert_eq!(s.moving_psnr_db(), None);
        assert_eq!(s.moving_fraction(), 0.0);
    }

    #[test]
    fn the_mean_frame_averages_pixels() {
        let (a, b) = (vec![0u8, 10, 200], vec![10u8, 20, 100]);
        assert_eq!(mean_frame([a.as_slice(), b.as_slice()]), Some(vec![5, 15, 150]));
        assert_eq!(mean_frame(std::iter::empty()), None);
    }
}
