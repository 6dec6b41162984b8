//! One classic CAN frame, and candump's `123#DEADBEEF` notation for it.

use std::fmt;

/// A classic CAN frame (up to 8 data bytes), as python-can delivers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    /// 11-bit standard or 29-bit extended identifier.
    pub id: u32,
    pub extended: bool,
    /// An error frame reported by the adapter (`id` and data are the
    /// adapter's error class, not a device's message).
    pub error: bool,
    /// A remote transmission request.
    pub remote: bool,
    pub len: u8,
    pub data: [u8; 8],
}

impl CanFrame {
    /// A standard-id data frame. Panics on more than 8 bytes: frames are
    /// built by the protocols, which know their sizes.
    pub fn new(id: u32, bytes: &[u8]) -> Self {
        assert!(bytes.len() <= 8, "a classic CAN frame carries at most 8 bytes");
        let mut data = [0; 8];
        data[..bytes.len()].copy_from_slice(bytes);
        Self { id, extended: id > 0x7FF, error: false, remote: false, len: bytes.len() as u8, data }
    }

    pub fn error_frame(class: u32) -> Self {
        Self { error: true, ..Self::new(class & 0x1FFF_FFFF, &[]) }
    }

    pub fn bytes(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    /// Parses candump's compact notation: `123#0102`, `1F334455#`,
    /// `123#R` (remote). Spaces and `.` between bytes are allowed.
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        let text = text.trim();
        let err = |why: Syntax| ParseError { text: text.to_string(), why };
        let (id_text, data_text) = text.split_once('#').ok_or_else(|| err(Syntax::NoHash))?;
        if id_text.is_empty() || id_text.len() > 8 {
            return Err(err(Syntax::IdLength));
        }
        let id = u32::from_str_radix(id_text, 16).map_err(|_| err(Syntax::IdNotHex(id_text.to_string())))?;
        // candump writes 3 digits for standard ids and 8 for extended ones.
        let extended = id_text.len() > 3 || id > 0x7FF;
        if id > 0x1FFF_FFFF {
            return Err(err(Syntax::IdTooWide(id)));
        }
        if data_text.eq_ignore_ascii_case("r") {
            return Ok(Self { extended, remote: true, ..Self::new(id, &[]) });
        }
        let hex: String = data_text.chars().filter(|c| *c != '.' && !c.is_whitespace()).collect();
        if !hex.len().is_multiple_of(2) {
            return Err(err(Syntax::OddDigits));
        }
        if hex.len() > 16 {
            return Err(err(Syntax::TooLong(hex.len() / 2)));
        }
        let mut bytes = Vec::with_capacity(8);
        for k in (0..hex.len()).step_by(2) {
            let b =
                u8::from_str_radix(&hex[k..k + 2], 16).map_err(|_| err(Syntax::ByteNotHex(hex[k..k + 2].into())))?;
            bytes.push(b);
        }
        Ok(Self { extended, ..Self::new(id, &bytes) })
    }
}

/// A frame in candump's notation that does not parse: the text and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{text}`: {why}")]
pub struct ParseError {
    pub text: String,
    pub why: Syntax,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Syntax {
    #[error("expected ID#DATA, e.g. 151#0101000000000000")]
    NoHash,
    #[error("the id must be 1–8 hex digits")]
    IdLength,
    #[error("`{0}` is not a hex id")]
    IdNotHex(String),
    #[error("id {0:#x} does not fit in 29 bits")]
    IdTooWide(u32),
    #[error("the data has an odd number of hex digits")]
    OddDigits,
    #[error("{0} data bytes; a classic CAN frame carries at most 8")]
    TooLong(usize),
    #[error("`{0}` is not a hex byte")]
    ByteNotHex(String),
}

/// Prints candump's notation, the inverse of [`CanFrame::parse`].
impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.extended {
            write!(f, "{:08X}#", self.id)?;
        } else {
            write!(f, "{:03X}#", self.id)?;
        }
        if self.remote {
            return write!(f, "R");
        }
        for b in self.bytes() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candump_notation_round_trips() {
        for text in ["151#0101320000000000", "2A5#0001ADB0FFFEA070", "12345678#", "7FF#R", "001#AA"] {
            let f = CanFrame::parse(text).unwrap();
            assert_eq!(f.to_string(), text);
        }
        let f = CanFrame::parse("155#00.01.5F.90").unwrap();
        assert_eq!((f.id, f.len, f.bytes()), (0x155, 4, &[0x00, 0x01, 0x5F, 0x90][..]));
        assert!(!f.extended);
        assert!(CanFrame::parse("00000155#").unwrap().extended);
    }

    #[test]
    fn bad_notation_says_what_is_wrong() {
        let why = |t: &str| CanFrame::parse(t).unwrap_err().why;
        assert_eq!(why("151"), Syntax::NoHash);
        assert_eq!(why("15G#00"), Syntax::IdNotHex("15G".into()));
        assert_eq!(why("151#000"), Syntax::OddDigits);
        assert_eq!(why("151#000102030405060708"), Syntax::TooLong(9));
        assert_eq!(why("3FFFFFFF#00"), Syntax::IdTooWide(0x3FFF_FFFF));
        assert!(CanFrame::parse("151").unwrap_err().to_string().contains("`151`: expected ID#DATA"));
    }
}
