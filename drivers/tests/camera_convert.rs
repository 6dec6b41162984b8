//! YUYV and MJPEG conversion against FFmpeg's own decode of the same
//! buffers (`scripts/make-camera-fixtures.py` made them with PyAV): a
//! packed YUYV frame, and an MJPEG frame with and without its Huffman
//! tables (many webcams leave them out).

use foresight_drivers::camera::convert::{mjpeg_to_rgb, yuyv_to_rgb, ConvertError};

const W: usize = 128;
const H: usize = 96;

fn fixture(name: &str) -> Vec<u8> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/camera").join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// (mean, largest) absolute difference per channel value.
fn difference(a: &[u8], b: &[u8]) -> (f64, u8) {
    assert_eq!(a.len(), b.len());
    let d: Vec<u8> = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).collect();
    (d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64, d.into_iter().max().unwrap_or(0))
}

#[test]
fn yuyv_matches_ffmpeg() {
    let (yuyv, reference) = (fixture("frame.yuyv"), fixture("frame.yuyv.ffmpeg.rgb"));
    let mut rgb = vec![0u8; W * H * 3];
    yuyv_to_rgb(&yuyv, W, H, W * 2, &mut rgb).unwrap();
    let (mean, max) = difference(&rgb, &reference);
    eprintln!("YUYV vs FFmpeg: mean {mean:.3}, max {max}");
    // FFmpeg's bilinear chroma differs from ours by a few levels at the frame's edges only.
    assert!(mean < 0.3 && max <= 16, "YUYV vs FFmpeg: mean {mean:.2}, max {max}");
}

#[test]
fn yuyv_rows_with_padding_are_read_at_their_stride() {
    let yuyv = fixture("frame.yuyv");
    let stride = W * 2 + 64;
    let mut padded = vec![0xAAu8; stride * H];
    for (row, src) in yuyv.chunks_exact(W * 2).enumerate() {
        padded[row * stride..row * stride + W * 2].copy_from_slice(src);
    }
    let (mut a, mut b) = (vec![0u8; W * H * 3], vec![0u8; W * H * 3]);
    yuyv_to_rgb(&yuyv, W, H, W * 2, &mut a).unwrap();
    yuyv_to_rgb(&padded, W, H, stride, &mut b).unwrap();
    assert_eq!(a, b);
}

#[test]
fn mjpeg_matches_ffmpeg_with_and_without_huffman_tables() {
    let reference = fixture("frame.jpg.ffmpeg.rgb");
    for name in ["frame.jpg", "frame-no-dht.jpg", "frame-webcam.jpg"] {
        let mut rgb = vec![0u8; W * H * 3];
        mjpeg_to_rgb(&fixture(name), W, H, &mut rgb).unwrap_or_else(|e| panic!("{name}: {e}"));
        let (mean, max) = difference(&rgb, &reference);
        eprintln!("{name} vs FFmpeg: mean {mean:.3}, max {max}");
        assert!(mean < 0.3 && max <= 16, "{name} vs FFmpeg: mean {mean:.2}, max {max}");
    }
}

#[test]
fn an_mjpeg_frame_of_another_size_or_cut_short_is_refused() {
    let jpeg = fixture("frame.jpg");
    let mut rgb = vec![0u8; 640 * 480 * 3];
    assert_eq!(
        mjpeg_to_rgb(&jpeg, 640, 480, &mut rgb),
        Err(ConvertError::JpegSize { width: 640, height: 480, got_w: W, got_h: H })
    );
    let e = mjpeg_to_rgb(&jpeg[..jpeg.len() / 3], W, H, &mut rgb);
    assert!(matches!(e, Err(ConvertError::Jpeg(_))), "{e:?}");
}
