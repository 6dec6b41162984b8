//! Dynamixel Protocol 2.0 (ROBOTIS X series: XL330, XL430, XM430, XM540):
//! instruction packets out, status packets in.
//!
//! A packet is `FF FF FD 00 | id | length (LE u16) | instruction | params | CRC-16 (LE)`,
//! where `length` counts the instruction, the params and the CRC. Inside the
//! instruction and params every `FF FF FD` is followed by a stuffed `FD`, so
//! that no header appears mid-packet; the CRC covers the stuffed bytes.

use super::PacketError;

pub const BROADCAST: u8 = 0xFE;
const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];

/// Instruction codes.
pub mod inst {
    pub const PING: u8 = 0x01;
    pub const READ: u8 = 0x02;
    pub const WRITE: u8 = 0x03;
    pub const REBOOT: u8 = 0x08;
    pub const STATUS: u8 = 0x55;
    pub const SYNC_READ: u8 = 0x82;
    pub const SYNC_WRITE: u8 = 0x83;
    pub const BULK_READ: u8 = 0x92;
}

/// The X series' control table (the fields this project uses).
pub mod table {
    /// (address, size in bytes)
    pub type Field = (u16, u8);
    pub const MODEL_NUMBER: Field = (0, 2);
    pub const DRIVE_MODE: Field = (10, 1);
    pub const OPERATING_MODE: Field = (11, 1);
    pub const HOMING_OFFSET: Field = (20, 4);
    pub const CURRENT_LIMIT: Field = (38, 2);
    pub const TORQUE_ENABLE: Field = (64, 1);
    pub const HARDWARE_ERROR_STATUS: Field = (70, 1);
    pub const GOAL_PWM: Field = (100, 2);
    pub const GOAL_CURRENT: Field = (102, 2);
    pub const GOAL_VELOCITY: Field = (104, 4);
    pub const PROFILE_VELOCITY: Field = (112, 4);
    pub const GOAL_POSITION: Field = (116, 4);
    pub const PRESENT_PWM: Field = (124, 2);
    pub const PRESENT_CURRENT: Field = (126, 2);
    pub const PRESENT_VELOCITY: Field = (128, 4);
    pub const PRESENT_POSITION: Field = (132, 4);
    pub const PRESENT_INPUT_VOLTAGE: Field = (144, 2);
    pub const PRESENT_TEMPERATURE: Field = (146, 1);

    /// `OPERATING_MODE` values.
    pub const MODE_CURRENT: u8 = 0;
    pub const MODE_VELOCITY: u8 = 1;
    pub const MODE_POSITION: u8 = 3;
    pub const MODE_EXTENDED_POSITION: u8 = 4;
    /// Position control with a current limit: ALOHA's grippers.
    pub const MODE_CURRENT_BASED_POSITION: u8 = 5;
    pub const MODE_PWM: u8 = 16;

    /// `DRIVE_MODE` bit 0: positive positions turn clockwise.
    pub const DRIVE_MODE_REVERSE: u8 = 0x01;
}

/// A model, by the number it answers a ping with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Model {
    pub name: &'static str,
    pub number: u16,
    /// Whether it has `GOAL_CURRENT` (current-based position mode).
    pub current_control: bool,
}

/// Every model has 4096 ticks per turn.
pub const TICKS_PER_TURN: f64 = 4096.0;

pub const MODELS: &[Model] = &[
    Model { name: "XL330-M077", number: 1190, current_control: true },
    Model { name: "XL330-M288", number: 1200, current_control: true },
    Model { name: "XL430-W250", number: 1060, current_control: false },
    Model { name: "XC430-W150", number: 1070, current_control: false },
    Model { name: "XC430-W240", number: 1080, current_control: false },
    Model { name: "XM430-W210", number: 1030, current_control: true },
    Model { name: "XM430-W350", number: 1020, current_control: true },
    Model { name: "XM540-W150", number: 1130, current_control: true },
    Model { name: "XM540-W270", number: 1120, current_control: true },
];

pub fn model_named(name: &str) -> Option<&'static Model> {
    MODELS.iter().find(|m| m.name.eq_ignore_ascii_case(name))
}

pub fn model_numbered(number: u16) -> Option<&'static Model> {
    MODELS.iter().find(|m| m.number == number)
}

/// CRC-16 with polynomial 0x8005, initial value 0, not reflected.
pub fn crc16(bytes: &[u8]) -> u16 {
    const TABLE: [u16; 256] = {
        let mut t = [0u16; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = (i as u16) << 8;
            let mut b = 0;
            while b < 8 {
                c = if c & 0x8000 != 0 { (c << 1) ^ 0x8005 } else { c << 1 };
                b += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    bytes.iter().fold(0u16, |crc, &b| (crc << 8) ^ TABLE[(((crc >> 8) as u8) ^ b) as usize])
}

/// One packet: `instruction` and `params` unstuffed.
pub fn encode(id: u8, instruction: u8, params: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(params.len() + 12);
    out.extend_from_slice(&HEADER);
    out.extend_from_slice(&[id, 0, 0]);
    let body_start = out.len();
    for &b in std::iter::once(&instruction).chain(params) {
        out.push(b);
        let n = out.len();
        if n >= 3 && out[n - 3..] == [0xFF, 0xFF, 0xFD] {
            out.push(0xFD);
        }
    }
    let length = (out.len() - body_start + 2) as u16;
    out[5..7].copy_from_slice(&length.to_le_bytes());
    let crc = crc16(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// `params` of an instruction addressing a control-table field.
fn addressed(field: table::Field, data: &[u8]) -> Vec<u8> {
    let mut p = field.0.to_le_bytes().to_vec();
    p.extend_from_slice(data);
    p
}

pub fn ping(id: u8) -> Vec<u8> {
    encode(id, inst::PING, &[])
}

pub fn read(id: u8, field: table::Field) -> Vec<u8> {
    encode(id, inst::READ, &addressed(field, &u16::from(field.1).to_le_bytes()))
}

/// Writes `value` (its low `field.1` bytes, little-endian).
pub fn write(id: u8, field: table::Field, value: i64) -> Vec<u8> {
    let bytes = value.to_le_bytes();
    encode(id, inst::WRITE, &addressed(field, &bytes[..field.1 as usize]))
}

/// One packet writing `field` of every motor: `(id, value)`.
pub fn sync_write(field: table::Field, values: &[(u8, i64)]) -> Vec<u8> {
    let mut p = addressed(field, &u16::from(field.1).to_le_bytes());
    for (id, v) in values {
        p.push(*id);
        p.extend_from_slice(&v.to_le_bytes()[..field.1 as usize]);
    }
    encode(BROADCAST, inst::SYNC_WRITE, &p)
}

/// One packet asking every motor in `ids` for `field`; each answers with a
/// status packet of its own, in the order of `ids`.
pub fn sync_read(field: table::Field, ids: &[u8]) -> Vec<u8> {
    let mut p = addressed(field, &u16::from(field.1).to_le_bytes());
    p.extend_from_slice(ids);
    encode(BROADCAST, inst::SYNC_READ, &p)
}

/// One packet asking each `(id, field)` for a field of its own.
pub fn bulk_read(reads: &[(u8, table::Field)]) -> Vec<u8> {
    let mut p = Vec::with_capacity(reads.len() * 5);
    for (id, (address, size)) in reads {
        p.push(*id);
        p.extend_from_slice(&address.to_le_bytes());
        p.extend_from_slice(&u16::from(*size).to_le_bytes());
    }
    encode(BROADCAST, inst::BULK_READ, &p)
}

/// A motor's reply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    pub id: u8,
    /// Bit 7: the alert (read `HARDWARE_ERROR_STATUS`); bits 0–6: [`StatusError`].
    pub error: u8,
    pub params: Vec<u8>,
}

impl Status {
    pub fn alert(&self) -> bool {
        self.error & 0x80 != 0
    }

    /// What went wrong with the instruction, if anything.
    pub fn instruction_error(&self) -> Option<&'static str> {
        Some(match self.error & 0x7F {
            0 => return None,
            1 => "result fail",
            2 => "instruction error",
            3 => "CRC error",
            4 => "data range error",
            5 => "data length error",
            6 => "data limit error",
            7 => "access error",
            _ => "unknown error",
        })
    }

    /// The params as a little-endian integer of `size` bytes, sign-extended.
    pub fn value(&self, size: u8) -> Result<i64, PacketError> {
        let n = size as usize;
        if self.params.len() < n || !(1..=4).contains(&n) {
            return Err(PacketError::Short { id: self.id, want: n, got: self.params.len() });
        }
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(&self.params[..n]);
        let shift = 64 - 8 * n as u32;
        Ok((i64::from_le_bytes(b) << shift) >> shift)
    }
}

/// `HARDWARE_ERROR_STATUS` bits, named.
pub fn hardware_errors(bits: u8) -> Vec<&'static str> {
    [(0, "input voltage"), (2, "overheating"), (3, "motor encoder"), (4, "electrical shock"), (5, "overload")]
        .iter()
        .filter(|(bit, _)| bits & (1 << bit) != 0)
        .map(|(_, name)| *name)
        .collect()
}

/// Where the next packet's header starts in `buf`, if one has.
pub fn header_at(buf: &[u8]) -> Option<usize> {
    buf.windows(4).position(|w| w == HEADER)
}

/// Any packet, unstuffed: the instruction (0x55 for a status) and its
/// params (for a status, the error byte first).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Packet {
    pub id: u8,
    pub instruction: u8,
    pub params: Vec<u8>,
}

/// Reads one packet from the front of `buf`, skipping noise before its
/// header. `Ok(None)`: not all of it has arrived yet. On success returns the
/// packet and how many bytes of `buf` it used; after an error, drop the
/// bytes up to one past [`header_at`] and read on.
pub fn decode(buf: &[u8]) -> Result<Option<(Packet, usize)>, PacketError> {
    let Some(start) = header_at(buf) else { return Ok(None) };
    let rest = &buf[start..];
    if rest.len() < 7 {
        return Ok(None);
    }
    let length = u16::from_le_bytes([rest[5], rest[6]]) as usize;
    if length < 3 {
        return Err(PacketError::Length { id: rest[4], length });
    }
    let total = 7 + length;
    if rest.len() < total {
        return Ok(None);
    }
    let packet = &rest[..total];
    let (want, got) = (crc16(&packet[..total - 2]), u16::from_le_bytes([packet[total - 2], packet[total - 1]]));
    if want != got {
        return Err(PacketError::Checksum { id: packet[4], want, got });
    }
    let body = unstuff(&packet[7..total - 2]);
    Ok(Some((Packet { id: packet[4], instruction: body[0], params: body[1..].to_vec() }, start + total)))
}

/// [`decode`] for a motor's reply.
pub fn decode_status(buf: &[u8]) -> Result<Option<(Status, usize)>, PacketError> {
    let Some((p, used)) = decode(buf)? else { return Ok(None) };
    if p.instruction != inst::STATUS {
        return Err(PacketError::NotStatus { id: p.id, instruction: p.instruction });
    }
    let Some((&error, params)) = p.params.split_first() else {
        return Err(PacketError::Length { id: p.id, length: 3 });
    };
    Ok(Some((Status { id: p.id, error, params: params.to_vec() }, used)))
}

/// A motor's reply, as the simulated chain sends it.
pub fn status(id: u8, error: u8, params: &[u8]) -> Vec<u8> {
    let mut p = Vec::with_capacity(params.len() + 1);
    p.push(error);
    p.extend_from_slice(params);
    encode(id, inst::STATUS, &p)
}

/// Removes the `FD` stuffed after each `FF FF FD`.
fn unstuff(stuffed: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(stuffed.len());
    let mut i = 0;
    while i < stuffed.len() {
        out.push(stuffed[i]);
        let n = out.len();
        if n >= 3 && out[n - 3..] == [0xFF, 0xFF, 0xFD] && stuffed.get(i + 1) == Some(&0xFD) {
            i += 1;
        }
        i += 1;
    }
    out
}
