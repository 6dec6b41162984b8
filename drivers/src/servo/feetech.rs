//! Feetech SCS/STS serial servos (STS3215: LeRobot's SO-100/SO-101, Koch
//! variants): instruction packets out, status packets in.
//!
//! A packet is `FF FF | id | length | instruction (or error) | params | checksum`,
//! with `length` = params + 2 and the checksum the low byte of the inverted
//! sum of id, length, instruction and params. STS words are little-endian;
//! signed fields are sign-magnitude (a sign bit, not two's complement).

use super::PacketError;

pub const BROADCAST: u8 = 0xFE;

pub mod inst {
    pub const PING: u8 = 0x01;
    pub const READ: u8 = 0x02;
    pub const WRITE: u8 = 0x03;
    pub const SYNC_READ: u8 = 0x82;
    pub const SYNC_WRITE: u8 = 0x83;
}

/// STS3215's memory table (the fields this project uses).
pub mod table {
    /// (address, size in bytes)
    pub type Field = (u8, u8);
    pub const MODEL_NUMBER: Field = (3, 2);
    pub const ID: Field = (5, 1);
    pub const MIN_ANGLE_LIMIT: Field = (9, 2);
    pub const MAX_ANGLE_LIMIT: Field = (11, 2);
    /// Sign bit 11.
    pub const HOMING_OFFSET: Field = (31, 2);
    pub const OPERATING_MODE: Field = (33, 1);
    pub const TORQUE_ENABLE: Field = (40, 1);
    pub const ACCELERATION: Field = (41, 1);
    pub const GOAL_POSITION: Field = (42, 2);
    pub const GOAL_TIME: Field = (44, 2);
    pub const GOAL_SPEED: Field = (46, 2);
    pub const LOCK: Field = (55, 1);
    /// Sign bit 15.
    pub const PRESENT_POSITION: Field = (56, 2);
    /// Sign bit 15.
    pub const PRESENT_SPEED: Field = (58, 2);
    /// Sign bit 10.
    pub const PRESENT_LOAD: Field = (60, 2);
    pub const PRESENT_VOLTAGE: Field = (62, 1);
    pub const PRESENT_TEMPERATURE: Field = (63, 1);
    pub const STATUS: Field = (65, 1);
    pub const MOVING: Field = (66, 1);
    pub const PRESENT_CURRENT: Field = (69, 2);

    /// Sign bits of the sign-magnitude fields.
    pub const SIGN_BIT_POSITION: u32 = 15;
    pub const SIGN_BIT_SPEED: u32 = 15;
    pub const SIGN_BIT_LOAD: u32 = 10;
    pub const SIGN_BIT_OFFSET: u32 = 11;
}

/// STS3215: 4096 steps per turn.
pub const TICKS_PER_TURN: f64 = 4096.0;
pub const STS3215_MODEL_NUMBER: u16 = 777;

/// Sign-magnitude (`sign_bit` set: negative) to an integer.
pub fn from_sign_magnitude(raw: u16, sign_bit: u32) -> i32 {
    let magnitude = i32::from(raw & !(1 << sign_bit));
    if raw & (1 << sign_bit) != 0 {
        -magnitude
    } else {
        magnitude
    }
}

/// An integer to sign-magnitude; `None` when its magnitude needs the sign
/// bit or more (it would be sent as another value).
pub fn to_sign_magnitude(value: i32, sign_bit: u32) -> Option<u16> {
    let magnitude = value.unsigned_abs();
    if magnitude >= 1 << sign_bit {
        return None;
    }
    Some(magnitude as u16 | if value < 0 { 1 << sign_bit } else { 0 })
}

fn checksum(bytes: &[u8]) -> u8 {
    !bytes.iter().fold(0u8, |s, &b| s.wrapping_add(b))
}

pub fn encode(id: u8, instruction: u8, params: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(params.len() + 6);
    out.extend_from_slice(&[0xFF, 0xFF, id, (params.len() + 2) as u8, instruction]);
    out.extend_from_slice(params);
    out.push(checksum(&out[2..]));
    out
}

pub fn ping(id: u8) -> Vec<u8> {
    encode(id, inst::PING, &[])
}

pub fn read(id: u8, field: table::Field) -> Vec<u8> {
    encode(id, inst::READ, &[field.0, field.1])
}

/// Writes the low `field.1` bytes of `raw`, little-endian.
pub fn write(id: u8, field: table::Field, raw: u32) -> Vec<u8> {
    let mut p = vec![field.0];
    p.extend_from_slice(&raw.to_le_bytes()[..field.1 as usize]);
    encode(id, inst::WRITE, &p)
}

pub fn sync_write(field: table::Field, values: &[(u8, u32)]) -> Vec<u8> {
    let mut p = vec![field.0, field.1];
    for (id, v) in values {
        p.push(*id);
        p.extend_from_slice(&v.to_le_bytes()[..field.1 as usize]);
    }
    encode(BROADCAST, inst::SYNC_WRITE, &p)
}

pub fn sync_read(field: table::Field, ids: &[u8]) -> Vec<u8> {
    let mut p = vec![field.0, field.1];
    p.extend_from_slice(ids);
    encode(BROADCAST, inst::SYNC_READ, &p)
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    pub id: u8,
    /// Bits: [`errors`].
    pub error: u8,
    pub params: Vec<u8>,
}

impl Status {
    /// The params as a little-endian unsigned word of `size` bytes.
    pub fn raw(&self, size: u8) -> Result<u32, PacketError> {
        let n = size as usize;
        if self.params.len() < n || !(1..=4).contains(&n) {
            return Err(PacketError::Short { id: self.id, want: n, got: self.params.len() });
        }
        let mut b = [0u8; 4];
        b[..n].copy_from_slice(&self.params[..n]);
        Ok(u32::from_le_bytes(b))
    }
}

/// The status error byte's bits, named.
pub fn errors(bits: u8) -> Vec<&'static str> {
    [(0, "input voltage"), (1, "angle sensor"), (2, "overheating"), (3, "overcurrent"), (5, "overload")]
        .iter()
        .filter(|(bit, _)| bits & (1 << bit) != 0)
        .map(|(_, name)| *name)
        .collect()
}

/// Where the next packet's header starts in `buf`: `FF FF` then an id that
/// is not `FF` (a third `FF` is more preamble).
pub fn header_at(buf: &[u8]) -> Option<usize> {
    (0..buf.len().saturating_sub(2)).find(|&i| buf[i] == 0xFF && buf[i + 1] == 0xFF && buf[i + 2] != 0xFF)
}

/// Reads one packet from the front of `buf` (noise before its header
/// skipped): an instruction packet and a status packet are framed alike,
/// the byte after the length being the instruction or the error.
/// `Ok(None)`: not all of it has arrived yet. After an error, drop the bytes
/// up to one past [`header_at`] and read on.
pub fn decode_status(buf: &[u8]) -> Result<Option<(Status, usize)>, PacketError> {
    let Some(start) = header_at(buf) else { return Ok(None) };
    let rest = &buf[start..];
    if rest.len() < 4 {
        return Ok(None);
    }
    let length = rest[3] as usize;
    if length < 2 {
        return Err(PacketError::Length { id: rest[2], length });
    }
    let total = 4 + length;
    if rest.len() < total {
        return Ok(None);
    }
    let packet = &rest[..total];
    let (want, got) = (checksum(&packet[2..total - 1]), packet[total - 1]);
    if want != got {
        return Err(PacketError::Checksum { id: packet[2], want: want.into(), got: got.into() });
    }
    Ok(Some((Status { id: packet[2], error: packet[4], params: packet[5..total - 1].to_vec() }, start + total)))
}

/// A motor's reply, as the simulated chain sends it.
pub fn status(id: u8, error: u8, params: &[u8]) -> Vec<u8> {
    encode(id, error, params)
}
