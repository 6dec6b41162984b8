//! Colour bars that scroll one step per frame, with the frame number drawn
//! in a box in the top-left corner.

use super::font;

/// Eight classic bar colours, RGB.
const BARS: [[u8; 3]; 8] = [
    [235, 235, 235],
    [235, 235, 16],
    [16, 235, 235],
    [16, 235, 16],
    [235, 16, 235],
    [235, 16, 16],
    [16, 16, 235],
    [16, 16, 16],
];

/// Generates RGB8 test frames of a fixed size.
#[derive(Debug, Clone)]
pub struct TestPattern {
    width: usize,
    height: usize,
    /// Two bar periods side by side, so any scroll offset is one slice.
    row: Vec<u8>,
    scale: usize,
}

impl TestPattern {
    pub fn new(width: u32, height: u32) -> Self {
        let (width, height) = (width as usize, height as usize);
        let bar_w = (width / BARS.len()).max(1);
        let period = bar_w * BARS.len();
        let mut row = Vec::with_capacity(2 * period * 3 + width * 3);
        for x in 0..(period + width) {
            row.extend_from_slice(&BARS[(x / bar_w) % BARS.len()]);
        }
        // Digits ~1/12 of the frame height, at least 1 pixel per font pixel.
        let scale = (height / (12 * font::HEIGHT)).max(1);
        Self { width, height, row, scale }
    }

    pub fn len(&self) -> usize {
        self.width * self.height * 3
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn period(&self) -> usize {
        self.row.len() / 3 - self.width
    }

    /// Writes frame `index` into `out` (`len()` bytes, RGB8, rows top to bottom).
    pub fn render(&self, index: u64, out: &mut [u8]) {
        assert_eq!(out.len(), self.len(), "test pattern buffer size");
        let row_bytes = self.width * 3;
        let shift = (index as usize * 4) % self.period();
        let src = &self.row[shift * 3..shift * 3 + row_bytes];
        for r in out.chunks_exact_mut(row_bytes) {
            r.copy_from_slice(src);
        }
        self.draw_number(index, out);
    }

    fn draw_number(&self, index: u64, out: &mut [u8]) {
        let digits: Vec<u8> = index.to_string().bytes().map(|b| b - b'0').collect();
        let s = self.scale;
        let cell = (font::WIDTH + 1) * s;
        let box_w = (digits.len() * cell + s).min(self.width);
        let box_h = ((font::HEIGHT + 2) * s).min(self.height);
        for y in 0..box_h {
            let row = &mut out[y * self.width * 3..(y * self.width + box_w) * 3];
            row.fill(0);
            let fy = (y / s).wrapping_sub(1);
            for (i, &d) in digits.iter().enumerate() {
                for fx in 0..font::WIDTH {
                    if font::lit(d, fx, fy) {
                        let x0 = s + i * cell + fx * s;
                        for x in x0..(x0 + s).min(box_w) {
                            row[x * 3..x * 3 + 3].fill(255);
                        }
                    }
                }
            }
        }
    }

    /// Reads the frame number back from a rendered frame (for tests and for
    /// checking a camera path end to end). None if the box is unreadable.
    pub fn read_number(&self, frame: &[u8]) -> Option<u64> {
        let s = self.scale;
        let cell = (font::WIDTH + 1) * s;
        let mut value: u64 = 0;
        let mut any = false;
        for i in 0.. {
            let x_cell = s + i * cell;
            if x_cell + font::WIDTH * s > self.width {
                break;
            }
            let px = |fx: usize, fy: usize| {
                let (x, y) = (x_cell + fx * s + s / 2, (fy + 1) * s + s / 2);
                frame[(y * self.width + x) * 3] > 127
            };
            let found = (0..10u8)
                .find(|&d| (0..font::HEIGHT).all(|fy| (0..font::WIDTH).all(|fx| px(fx, fy) == font::lit(d, fx, fy))));
            match found {
                Some(d) => {
                    value = value * 10 + d as u64;
                    any = true;
                }
                None => break,
            }
        }
        any.then_some(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_number_reads_back() {
        let p = TestPattern::new(320, 240);
        let mut buf = vec![0; p.len()];
        for n in [0u64, 7, 42, 1234, 987654] {
            p.render(n, &mut buf);
            assert_eq!(p.read_number(&buf), Some(n));
        }
    }

    #[test]
    fn the_pattern_moves() {
        let p = TestPattern::new(64, 48);
        let (mut a, mut b) = (vec![0; p.len()], vec![0; p.len()]);
        p.render(1, &mut a);
        p.render(2, &mut b);
        // Bottom rows (below the number box) differ because the bars scroll.
        let last_row = 47 * 64 * 3;
        assert_ne!(a[last_row..], b[last_row..]);
    }

    #[test]
    fn tiny_frames_do_not_panic() {
        let p = TestPattern::new(3, 2);
        let mut buf = vec![0; p.len()];
        p.render(99, &mut buf);
    }
}
