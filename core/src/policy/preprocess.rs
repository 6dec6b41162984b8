//! Frames into the policy's input, the same way for inference, training and
//! evaluation: a box-filter resize to the policy's size, then CHW floats in
//! [0, 1] (shifted by a few pixels when training, DETR/ACT's RandomShift).

/// Appends an HWC RGB frame as CHW floats in [0, 1], shifted by (dy, dx)
/// with replicated borders (RandomShift).
pub fn shifted_chw(rgb: &[u8], h: usize, w: usize, dy: i64, dx: i64, out: &mut Vec<f32>) {
    for ch in 0..3 {
        for y in 0..h {
            let sy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
            for x in 0..w {
                let sx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
                out.push(rgb[(sy * w + sx) * 3 + ch] as f32 / 255.0);
            }
        }
    }
}

/// Resize of an HWC RGB frame: each output pixel is the mean of the source
/// pixels under it (a box filter; one pixel when enlarging). Nearest
/// neighbour, as before, kept 1 pixel in 16 of a 480×640 render at 120×160:
/// a policy trained on 240×320 recordings then saw other textures (and a
/// thinner cube) when the same scene came at 480×640.
pub fn resize_rgb(rgb: &[u8], h: usize, w: usize, to_h: usize, to_w: usize) -> Vec<u8> {
    if (h, w) == (to_h, to_w) {
        return rgb.to_vec();
    }
    // The source rows (columns) under output row (column) i: [lo, hi).
    let span = |i: usize, from: usize, to: usize| {
        let lo = (i * from / to).min(from - 1);
        (lo, ((i + 1) * from / to).clamp(lo + 1, from))
    };
    let mut out = Vec::with_capacity(to_h * to_w * 3);
    for y in 0..to_h {
        let (y0, y1) = span(y, h, to_h);
        for x in 0..to_w {
            let (x0, x1) = span(x, w, to_w);
            let mut sum = [0u32; 3];
            for sy in y0..y1 {
                for p in rgb[(sy * w + x0) * 3..(sy * w + x1) * 3].chunks_exact(3) {
                    sum.iter_mut().zip(p).for_each(|(s, v)| *s += *v as u32);
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            out.extend(sum.iter().map(|s| ((s + n / 2) / n) as u8));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::resize_rgb;

    #[test]
    fn shrinking_averages_the_pixels_under_each_output_pixel() {
        // 2×4 → 1×2: each output pixel is the mean of a 2×2 block.
        let px = |v: u8| [v, v / 2, 255 - v];
        let src: Vec<u8> = [10u8, 20, 100, 200, 30, 40, 120, 220].iter().flat_map(|v| px(*v)).collect();
        let out = resize_rgb(&src, 2, 4, 1, 2);
        assert_eq!(out.len(), 6);
        assert_eq!(out[0], 25, "mean of 10, 20, 30, 40");
        assert_eq!(out[3], 160, "mean of 100, 200, 120, 220");
        assert_eq!(out[2], 230, "blue: mean of 245, 235, 225, 215");
        // A small red square survives a 4× shrink as a tinted pixel, not a coin toss.
        let mut big = vec![0u8; 8 * 8 * 3];
        for (y, x) in [(1, 1), (1, 2), (2, 1), (2, 2)] {
            big[(y * 8 + x) * 3] = 240;
        }
        let small = resize_rgb(&big, 8, 8, 2, 2);
        assert_eq!(small[0], 60, "a quarter of the 4×4 block was red");
        // Enlarging repeats pixels; the same size is a copy.
        assert_eq!(resize_rgb(&[1, 2, 3], 1, 1, 2, 2), vec![1, 2, 3, 1, 2, 3, 1, 2, 3, 1, 2, 3]);
        assert_eq!(resize_rgb(&src, 2, 4, 2, 4), src);
    }
}
