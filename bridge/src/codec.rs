//! Camera frames on the way out: JPEG for RGB8 (a 480×640 frame is 921,600
//! bytes raw and about 40 kB at quality 85), the bytes as they are otherwise.

use foresight_runtime::msg::{FrameHeader, PixelFormat};
use foresight_runtime::setup::FrameCodec;

use crate::wire::{self, Body, WireError};

#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("JPEG encoding of a {w}×{h} frame failed: {detail}")]
    Encode { w: u32, h: u32, detail: String },
    #[error("a JPEG frame does not decode: {0}")]
    Decode(String),
    #[error("a frame of {got} bytes where its header ({w}×{h}, {format:?}) needs {expected}")]
    Length { got: usize, expected: usize, w: u32, h: u32, format: PixelFormat },
}

/// A frame as one sample. RGB8 goes as JPEG when `codec` says so; other
/// formats (depth, YUYV) always go raw: JPEG would corrupt depth.
pub fn encode_frame(header: &FrameHeader, bytes: &[u8], codec: FrameCodec, quality: u8) -> Result<Vec<u8>, CodecError> {
    let (w, h) = (header.width, header.height);
    let needed = header.payload_len();
    if bytes.len() < needed {
        return Err(CodecError::Length { got: bytes.len(), expected: needed, w, h, format: header.format });
    }
    if codec == FrameCodec::Raw || header.format != PixelFormat::Rgb8 {
        return Ok(wire::encode(Body::Raw, header, &bytes[..needed]));
    }
    let row = w as usize * 3;
    let stride = header.stride as usize;
    let packed: std::borrow::Cow<[u8]> = match stride == row {
        true => bytes[..row * h as usize].into(),
        false => (0..h as usize).flat_map(|y| &bytes[y * stride..y * stride + row]).copied().collect::<Vec<_>>().into(),
    };
    let mut jpeg = Vec::with_capacity(row * h as usize / 10);
    let encoder = jpeg_encoder::Encoder::new(&mut jpeg, quality);
    encoder.encode(&packed, w as u16, h as u16, jpeg_encoder::ColorType::Rgb).map_err(|e| CodecError::Encode {
        w,
        h,
        detail: e.to_string(),
    })?;
    let mut packed_header = *header;
    packed_header.stride = row as u32;
    Ok(wire::encode(Body::Jpeg, &packed_header, &jpeg))
}

/// A frame sample back into its header and bytes (packed rows).
pub fn decode_frame(sample: &[u8]) -> Result<(FrameHeader, Vec<u8>), CodecError> {
    let (body, header, payload) = wire::decode::<FrameHeader>(sample)?;
    let expected = header.payload_len();
    let bytes = match body {
        Body::Raw => payload.to_vec(),
        Body::Jpeg => {
            use zune_jpeg::zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions};
            let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
            let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(payload), options);
            d.decode().map_err(|e| CodecError::Decode(e.to_string()))?
        }
        Body::Message => return Err(WireError::Unexpected(Body::Message, Body::Raw).into()),
    };
    if bytes.len() != expected {
        let (w, h, format) = (header.width, header.height, header.format);
        return Err(CodecError::Length { got: bytes.len(), expected, w, h, format });
    }
    Ok((header, bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth test image (JPEG's error is small on it, as on camera images).
    fn gradient(w: u32, h: u32) -> Vec<u8> {
        let mut v = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                v.extend_from_slice(&[(x * 255 / w) as u8, (y * 255 / h) as u8, ((x + y) * 127 / (w + h)) as u8]);
            }
        }
        v
    }

    #[test]
    fn a_jpeg_frame_comes_back_within_the_codecs_error_and_much_smaller() {
        let (w, h) = (640, 480);
        let rgb = gradient(w, h);
        let mut header = FrameHeader::new(w, h, PixelFormat::Rgb8);
        header.header.timestamp_ns = 42;
        let sample = encode_frame(&header, &rgb, FrameCodec::Jpeg, 85).unwrap();
        assert!(sample.len() < rgb.len() / 10, "{} bytes", sample.len());
        let (back_header, back) = decode_frame(&sample).unwrap();
        assert_eq!(back_header.header.timestamp_ns, 42);
        let mse: f64 =
            rgb.iter().zip(&back).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum::<f64>() / rgb.len() as f64;
        let psnr = 10.0 * (255.0f64 * 255.0 / mse.max(1e-9)).log10();
        assert!(psnr > 35.0, "PSNR {psnr:.1} dB");
    }

    #[test]
    fn raw_and_depth_frames_come_back_exactly() {
        let mut depth = FrameHeader::new(4, 2, PixelFormat::Depth16);
        depth.header.sequence = 9;
        let bytes: Vec<u8> = (0..16).collect();
        for codec in [FrameCodec::Jpeg, FrameCodec::Raw] {
            let (h, back) = decode_frame(&encode_frame(&depth, &bytes, codec, 85).unwrap()).unwrap();
            assert_eq!((h.header.sequence, back.as_slice()), (9, bytes.as_slice()));
        }
    }

    #[test]
    fn a_short_or_corrupt_frame_is_an_error_not_a_panic() {
        let header = FrameHeader::new(8, 8, PixelFormat::Rgb8);
        assert!(matches!(encode_frame(&header, &[0; 10], FrameCodec::Jpeg, 85), Err(CodecError::Length { .. })));
        let mut sample = encode_frame(&header, &gradient(8, 8), FrameCodec::Jpeg, 85).unwrap();
        let n = sample.len();
        sample.truncate(n - n / 2);
        assert!(decode_frame(&sample).is_err());
    }
}
