//! What crosses the link: one Zenoh sample per bus message.
//!
//! ```text
//! "FSB1"  kind:u8  size:u32 (LE, bytes of the fixed-size part)  fixed part  [payload]
//! ```
//!
//! The fixed part is the message (or a slice's header) exactly as it lies on
//! the bus, `#[repr(C)]`; both hosts run the same build of Foresight, and a
//! size that differs says they do not. Times in it are the sender's clock;
//! [`Retime`] moves them into the receiver's.

use foresight_runtime::msg::{
    ActionChunk, ArmCommand, ArmState, ControlMode, Episode, FrameHeader, Header, ImaginationScore, ImaginedHeader,
    Message, SimStatus,
};

const MAGIC: &[u8; 4] = b"FSB1";
const PREFIX: usize = 4 + 1 + 4;

/// How the part after the fixed-size header is coded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Body {
    /// A fixed-size message alone.
    Message = 0,
    /// A slice's bytes as they are.
    Raw = 1,
    /// A slice of packed RGB8 as JPEG.
    Jpeg = 2,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("not a Foresight bridge sample ({0} bytes, no FSB1 mark)")]
    NotOurs(usize),
    #[error("unknown body kind {0}")]
    Kind(u8),
    #[error("the message is {got} bytes here {expected}: the other host runs a different build of Foresight")]
    Size { got: usize, expected: usize },
    #[error("a {0:?} sample where a {1:?} was expected")]
    Unexpected(Body, Body),
}

fn bytes_of<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: bus messages are `#[repr(C)]`, `Copy` and free of pointers;
    // iceoryx2 copies them bytewise between processes the same way.
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, std::mem::size_of::<T>()) }
}

fn read<T: Copy>(bytes: &[u8]) -> T {
    debug_assert_eq!(bytes.len(), std::mem::size_of::<T>());
    // SAFETY: the length is checked by the caller and every bus message is
    // valid for any bit pattern its sender produced (plain numbers and arrays).
    unsafe { std::ptr::read_unaligned(bytes.as_ptr() as *const T) }
}

/// `fixed` behind the prefix, then `payload`.
pub fn encode<T: Copy>(body: Body, fixed: &T, payload: &[u8]) -> Vec<u8> {
    let f = bytes_of(fixed);
    let mut out = Vec::with_capacity(PREFIX + f.len() + payload.len());
    out.extend_from_slice(MAGIC);
    out.push(body as u8);
    out.extend_from_slice(&(f.len() as u32).to_le_bytes());
    out.extend_from_slice(f);
    out.extend_from_slice(payload);
    out
}

/// The body kind, the fixed part and the payload of a sample.
pub fn decode<T: Copy>(bytes: &[u8]) -> Result<(Body, T, &[u8]), WireError> {
    if bytes.len() < PREFIX || &bytes[..4] != MAGIC {
        return Err(WireError::NotOurs(bytes.len()));
    }
    let body = match bytes[4] {
        0 => Body::Message,
        1 => Body::Raw,
        2 => Body::Jpeg,
        k => return Err(WireError::Kind(k)),
    };
    let size = u32::from_le_bytes(bytes[5..9].try_into().expect("4 bytes")) as usize;
    let expected = std::mem::size_of::<T>();
    if size != expected || bytes.len() < PREFIX + size {
        return Err(WireError::Size { got: size, expected });
    }
    Ok((body, read(&bytes[PREFIX..PREFIX + size]), &bytes[PREFIX + size..]))
}

/// A fixed-size message alone.
pub fn decode_message<T: Copy>(bytes: &[u8]) -> Result<T, WireError> {
    let (body, msg, _) = decode::<T>(bytes)?;
    match body {
        Body::Message => Ok(msg),
        other => Err(WireError::Unexpected(other, Body::Message)),
    }
}

/// Moves every time a message carries from the sender's clock into ours:
/// `ours = theirs - offset`, where `offset` is how far their clock is ahead.
pub trait Retime {
    fn retime(&mut self, offset_ns: i64);
}

fn shift(t: &mut u64, offset_ns: i64) {
    if *t != 0 {
        *t = (*t as i64).wrapping_sub(offset_ns).max(0) as u64;
    }
}

fn shift_header(h: &mut Header, offset_ns: i64) {
    shift(&mut h.timestamp_ns, offset_ns);
    shift(&mut h.publish_ns, offset_ns);
}

macro_rules! retime_header_only {
    ($($t:ty),*) => {$(
        impl Retime for $t {
            fn retime(&mut self, offset_ns: i64) {
                shift_header(self.header_mut(), offset_ns);
            }
        }
    )*};
}
retime_header_only!(ArmState, ArmCommand, ControlMode, SimStatus, Episode, FrameHeader);

macro_rules! retime_observation {
    ($($t:ty),*) => {$(
        impl Retime for $t {
            fn retime(&mut self, offset_ns: i64) {
                shift_header(self.header_mut(), offset_ns);
                shift(&mut self.observation_ns, offset_ns);
            }
        }
    )*};
}
retime_observation!(ActionChunk, ImaginedHeader, ImaginationScore);

#[cfg(test)]
mod tests {
    use super::*;
    use foresight_runtime::msg::PixelFormat;

    #[test]
    fn a_message_survives_the_trip_with_its_header() {
        let mut cmd = ArmCommand::position_target(&[0.1, -0.2, 0.3]);
        cmd.header = Header { timestamp_ns: 11, publish_ns: 12, sequence: 13 };
        let bytes = encode(Body::Message, &cmd, &[]);
        let back: ArmCommand = decode_message(&bytes).unwrap();
        assert_eq!(back.header, cmd.header);
        assert_eq!(back.positions(), cmd.positions());
    }

    #[test]
    fn a_wrong_size_or_a_foreign_sample_is_refused() {
        let state = ArmState::new(&[0.5; 7]);
        let bytes = encode(Body::Message, &state, &[]);
        assert!(matches!(decode_message::<ActionChunk>(&bytes), Err(WireError::Size { .. })));
        assert_eq!(decode_message::<ArmState>(b"hello world").unwrap_err(), WireError::NotOurs(11));
        let frame = FrameHeader::new(2, 2, PixelFormat::Rgb8);
        let bytes = encode(Body::Raw, &frame, &[0; 12]);
        assert_eq!(decode_message::<FrameHeader>(&bytes).unwrap_err(), WireError::Unexpected(Body::Raw, Body::Message));
        let (body, h, payload) = decode::<FrameHeader>(&bytes).unwrap();
        assert_eq!((body, h.width, payload.len()), (Body::Raw, 2, 12));
    }

    #[test]
    fn retiming_moves_every_time_and_leaves_unset_ones() {
        let mut chunk = ActionChunk { observation_ns: 5_000, ..Default::default() };
        chunk.header = Header { timestamp_ns: 5_000, publish_ns: 6_000, sequence: 7 };
        chunk.retime(1_000);
        assert_eq!((chunk.header.timestamp_ns, chunk.header.publish_ns, chunk.observation_ns), (4_000, 5_000, 4_000));
        assert_eq!(chunk.header.sequence, 7);
        let mut unset = ControlMode::new(foresight_runtime::msg::Mode::Hold, "");
        unset.retime(-3);
        assert_eq!(unset.header.timestamp_ns, 0);
    }
}
