//! What a UVC webcam hands over, into packed RGB: YUYV 4:2:2 (BT.601,
//! limited range, as UVC specifies; chroma interpolated to each pixel) and MJPEG (decoded by `zune-jpeg`, which
//! also fills in the standard Huffman tables that webcams leave out). Both
//! write straight into the caller's buffer: the camera node's loaned
//! shared-memory slice. Checked against FFmpeg's own decode of the same
//! buffers (`drivers/tests/camera_convert.rs`).

use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConvertError {
    #[error("a {width}×{height} YUYV frame needs {need} bytes with rows of {stride}; the buffer has {got}")]
    ShortYuyv { width: usize, height: usize, stride: usize, need: usize, got: usize },
    #[error("the RGB buffer has {got} bytes; {width}×{height} needs {need}")]
    ShortRgb { width: usize, height: usize, need: usize, got: usize },
    #[error("YUYV needs an even width, not {0}")]
    OddWidth(usize),
    #[error("MJPEG frame: {0}")]
    Jpeg(String),
    #[error("MJPEG frame is {got_w}×{got_h}; the camera was set to {width}×{height}")]
    JpegSize { width: usize, height: usize, got_w: usize, got_h: usize },
}

/// One YUYV frame (`Y0 U Y1 V` per pixel pair, rows `stride` bytes apart)
/// into `rgb` (`width × height × 3`).
pub fn yuyv_to_rgb(
    yuyv: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    rgb: &mut [u8],
) -> Result<(), ConvertError> {
    if !width.is_multiple_of(2) {
        return Err(ConvertError::OddWidth(width));
    }
    let need = if height == 0 { 0 } else { stride * (height - 1) + width * 2 };
    if stride < width * 2 || yuyv.len() < need {
        return Err(ConvertError::ShortYuyv { width, height, stride, need, got: yuyv.len() });
    }
    check_rgb(rgb, width, height)?;
    let pairs = width / 2;
    for (row, out) in rgb.chunks_exact_mut(width * 3).take(height).enumerate() {
        let src = &yuyv[row * stride..row * stride + width * 2];
        for (i, px) in out.chunks_exact_mut(6).enumerate() {
            let pair = &src[i * 4..i * 4 + 4];
            // A pair's chroma sits between its two pixels (as FFmpeg takes it):
            // each pixel gets ¾ of its own pair's and ¼ of the neighbour's on its side.
            let prev = &src[i.saturating_sub(1) * 4..][..4];
            let next = &src[(i + 1).min(pairs - 1) * 4..][..4];
            let (u, v) = (3 * pair[1] as i32 + 2, 3 * pair[3] as i32 + 2);
            write_rgb(pair[0], (u + prev[1] as i32) >> 2, (v + prev[3] as i32) >> 2, &mut px[..3]);
            write_rgb(pair[2], (u + next[1] as i32) >> 2, (v + next[3] as i32) >> 2, &mut px[3..]);
        }
    }
    Ok(())
}

/// BT.601 limited range in 16.16 fixed point: 1.164, 1.596, 0.391, 0.813, 2.018.
#[inline(always)]
fn write_rgb(y: u8, u: i32, v: i32, dst: &mut [u8]) {
    let (u, v) = (u - 128, v - 128);
    let y = (y as i32 - 16) * 76_309 + (1 << 15);
    dst[0] = clamp_u8((y + 104_597 * v) >> 16);
    dst[1] = clamp_u8((y - 25_675 * u - 53_279 * v) >> 16);
    dst[2] = clamp_u8((y + 132_201 * u) >> 16);
}

/// One MJPEG frame into `rgb`; the frame must be `width × height` and whole
/// (end-of-image marker present: a frame cut short on the USB is refused).
pub fn mjpeg_to_rgb(jpeg: &[u8], width: usize, height: usize, rgb: &mut [u8]) -> Result<(), ConvertError> {
    check_rgb(rgb, width, height)?;
    // Some cameras pad the buffer after the marker.
    let tail = &jpeg[jpeg.len().saturating_sub(64)..];
    if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        return Err(ConvertError::Jpeg(format!("cut short ({} bytes, no end-of-image marker)", jpeg.len())));
    }
    let with_tables;
    let jpeg = if lacks_huffman_tables(jpeg) {
        // zune-jpeg fills in the standard tables for frames marked as
        // Motion-JPEG (an `AVI1` APP0 segment, which UVC webcams write); mark
        // the ones that left both out.
        with_tables = [&jpeg[..2], &AVI1_APP0[..], &jpeg[2..]].concat();
        &with_tables[..]
    } else {
        jpeg
    };
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(jpeg), options);
    decoder.decode_headers().map_err(|e| ConvertError::Jpeg(e.to_string()))?;
    let (got_w, got_h) = decoder.dimensions().ok_or_else(|| ConvertError::Jpeg("no frame header".into()))?;
    if (got_w, got_h) != (width, height) {
        return Err(ConvertError::JpegSize { width, height, got_w, got_h });
    }
    decoder.decode_into(&mut rgb[..width * height * 3]).map_err(|e| ConvertError::Jpeg(e.to_string()))
}

/// An APP0 segment saying "AVI1" (Motion-JPEG): length 16, then the tag and padding.
const AVI1_APP0: [u8; 18] = [0xFF, 0xE0, 0, 16, b'A', b'V', b'I', b'1', 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];

/// Whether the segments before the scan hold neither a Huffman table (DHT)
/// nor the Motion-JPEG mark that lets a decoder assume the standard ones.
fn lacks_huffman_tables(jpeg: &[u8]) -> bool {
    let mut i = 2;
    while i + 4 <= jpeg.len() && jpeg[i] == 0xFF {
        let marker = jpeg[i + 1];
        let length = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        match marker {
            0xC4 => return false,
            0xE0 if jpeg.get(i + 4..i + 8) == Some(b"AVI1") => return false,
            0xDA => return true,
            _ => i += 2 + length,
        }
    }
    false
}

fn check_rgb(rgb: &[u8], width: usize, height: usize) -> Result<(), ConvertError> {
    let need = width * height * 3;
    if rgb.len() < need {
        return Err(ConvertError::ShortRgb { width, height, need, got: rgb.len() });
    }
    Ok(())
}

fn clamp_u8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limited_range_black_white_and_grey_map_to_full_range() {
        // Y 16 / 235 / 126 with neutral chroma: black, white, mid grey.
        let yuyv = [16, 128, 235, 128, 126, 128, 126, 128];
        let mut rgb = [0u8; 12];
        yuyv_to_rgb(&yuyv, 4, 1, 8, &mut rgb).unwrap();
        assert_eq!(&rgb[..6], &[0, 0, 0, 255, 255, 255]);
        assert!(rgb[6..].iter().all(|&v| v == 128), "{rgb:?}");
    }

    #[test]
    fn short_buffers_and_odd_widths_are_refused() {
        let mut rgb = [0u8; 12];
        assert_eq!(
            yuyv_to_rgb(&[0; 7], 4, 1, 8, &mut rgb),
            Err(ConvertError::ShortYuyv { width: 4, height: 1, stride: 8, need: 8, got: 7 })
        );
        assert_eq!(yuyv_to_rgb(&[0; 8], 3, 1, 8, &mut rgb), Err(ConvertError::OddWidth(3)));
        assert!(matches!(yuyv_to_rgb(&[0; 16], 4, 2, 8, &mut rgb), Err(ConvertError::ShortRgb { need: 24, .. })));
        assert!(matches!(mjpeg_to_rgb(b"not a jpeg", 4, 1, &mut rgb), Err(ConvertError::Jpeg(_))));
    }
}
