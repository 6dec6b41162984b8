//! Damiao management frames on id 0x7FF: read, write and store a motor's
//! registers, and ask it for a status reply. Every frame is
//! `slave_id (LE u16) | command | register | value (LE, 4 bytes)`; the
//! motor answers a read or a write on its master id with the same layout
//! and the register's value. Registers 7–10, 13–16 and 35–36 hold integers,
//! the others 32-bit floats.

use serde::Serialize;

use super::{CanFrame, DecodeError};

pub const MANAGEMENT_ID: u32 = 0x7FF;

const READ: u8 = 0x33;
const WRITE: u8 = 0x55;
const STORE: u8 = 0xAA;
const REFRESH: u8 = 0xCC;

/// Registers this project reads or writes by name.
pub mod rid {
    pub const MST_ID: u8 = 7;
    pub const ESC_ID: u8 = 8;
    pub const TIMEOUT: u8 = 9;
    pub const CTRL_MODE: u8 = 10;
    /// The MIT position range (±PMAX rad), velocity (±VMAX rad/s), torque (±TMAX N·m).
    pub const PMAX: u8 = 21;
    pub const VMAX: u8 = 22;
    pub const TMAX: u8 = 23;
}

/// The registers the motor keeps, by number, with their names.
pub const REGISTERS: &[(u8, &str)] = &[
    (0, "UV_Value"),
    (1, "KT_Value"),
    (2, "OT_Value"),
    (3, "OC_Value"),
    (4, "ACC"),
    (5, "DEC"),
    (6, "MAX_SPD"),
    (7, "MST_ID"),
    (8, "ESC_ID"),
    (9, "TIMEOUT"),
    (10, "CTRL_MODE"),
    (11, "Damp"),
    (12, "Inertia"),
    (13, "hw_ver"),
    (14, "sw_ver"),
    (15, "SN"),
    (16, "NPP"),
    (17, "Rs"),
    (18, "LS"),
    (19, "Flux"),
    (20, "Gr"),
    (21, "PMAX"),
    (22, "VMAX"),
    (23, "TMAX"),
    (24, "I_BW"),
    (25, "KP_ASR"),
    (26, "KI_ASR"),
    (27, "KP_APR"),
    (28, "KI_APR"),
    (29, "OV_Value"),
    (30, "GREF"),
    (31, "Deta"),
    (32, "V_BW"),
    (33, "IQ_c1"),
    (34, "VL_c1"),
    (35, "can_br"),
    (36, "sub_ver"),
    (50, "u_off"),
    (51, "v_off"),
    (52, "k1"),
    (53, "k2"),
    (54, "m_off"),
    (55, "dir"),
    (80, "p_m"),
    (81, "xout"),
];

pub fn register_name(rid: u8) -> Option<&'static str> {
    REGISTERS.iter().find(|(r, _)| *r == rid).map(|(_, n)| *n)
}

pub fn register_by_name(name: &str) -> Option<u8> {
    REGISTERS.iter().find(|(_, n)| n.eq_ignore_ascii_case(name)).map(|(r, _)| *r)
}

pub fn holds_integer(rid: u8) -> bool {
    matches!(rid, 7..=10 | 13..=16 | 35..=36)
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(untagged)]
pub enum RegisterValue {
    Integer(u32),
    Float(f32),
}

impl RegisterValue {
    fn from_bytes(rid: u8, b: [u8; 4]) -> Self {
        if holds_integer(rid) {
            Self::Integer(u32::from_le_bytes(b))
        } else {
            Self::Float(f32::from_le_bytes(b))
        }
    }

    fn to_bytes(self) -> [u8; 4] {
        match self {
            Self::Integer(v) => v.to_le_bytes(),
            Self::Float(v) => v.to_le_bytes(),
        }
    }

    pub fn as_f64(self) -> f64 {
        match self {
            Self::Integer(v) => f64::from(v),
            Self::Float(v) => f64::from(v),
        }
    }
}

/// A frame to id 0x7FF.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "message", rename_all = "kebab-case")]
pub enum Management {
    ReadRegister {
        slave_id: u16,
        register: u8,
    },
    WriteRegister {
        slave_id: u16,
        register: u8,
        value: RegisterValue,
    },
    /// Store every register in flash (the motor must be disabled).
    Store {
        slave_id: u16,
    },
    /// Ask for a status reply without a command.
    Refresh {
        slave_id: u16,
    },
}

pub fn encode(m: &Management) -> CanFrame {
    let (slave, cmd, register, value) = match *m {
        Management::ReadRegister { slave_id, register } => (slave_id, READ, register, [0; 4]),
        Management::WriteRegister { slave_id, register, value } => (slave_id, WRITE, register, value.to_bytes()),
        Management::Store { slave_id } => (slave_id, STORE, 0, [0; 4]),
        Management::Refresh { slave_id } => (slave_id, REFRESH, 0, [0; 4]),
    };
    let s = slave.to_le_bytes();
    CanFrame::new(MANAGEMENT_ID, &[s[0], s[1], cmd, register, value[0], value[1], value[2], value[3]])
}

pub fn decode(frame: &CanFrame) -> Result<Management, DecodeError> {
    DecodeError::check_data_frame(frame)?;
    if frame.id != MANAGEMENT_ID {
        return Err(DecodeError::UnknownId { id: frame.id });
    }
    let d = frame.bytes();
    if d.len() != 8 {
        return Err(DecodeError::WrongLength { id: frame.id, expected: 8, got: frame.len });
    }
    let slave_id = u16::from_le_bytes([d[0], d[1]]);
    let register = d[3];
    Ok(match d[2] {
        READ => Management::ReadRegister { slave_id, register },
        WRITE => Management::WriteRegister {
            slave_id,
            register,
            value: RegisterValue::from_bytes(register, [d[4], d[5], d[6], d[7]]),
        },
        STORE => Management::Store { slave_id },
        REFRESH => Management::Refresh { slave_id },
        code => return Err(DecodeError::UnknownCode { id: frame.id, code }),
    })
}

/// A motor's answer to a register read or write, on its master id.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RegisterReply {
    pub slave_id: u16,
    pub written: bool,
    pub register: u8,
    pub value: RegisterValue,
}

/// The register reply in `frame`, if it is one: byte 2 the read or write
/// command, byte 3 a register the motor has. (An MIT status reply could
/// in principle look alike; its byte 1 would have to be 0, a position at
/// the very bottom of the range.)
pub fn register_reply(frame: &CanFrame) -> Option<RegisterReply> {
    let d = frame.bytes();
    if d.len() != 8 || !matches!(d[2], READ | WRITE) || d[1] != 0 || register_name(d[3]).is_none() {
        return None;
    }
    Some(RegisterReply {
        slave_id: u16::from_le_bytes([d[0], d[1]]),
        written: d[2] == WRITE,
        register: d[3],
        value: RegisterValue::from_bytes(d[3], [d[4], d[5], d[6], d[7]]),
    })
}

/// The frame a motor answers a read or write with (the simulated motors).
pub fn encode_register_reply(master_id: u32, r: &RegisterReply) -> CanFrame {
    let s = r.slave_id.to_le_bytes();
    let v = r.value.to_bytes();
    let cmd = if r.written { WRITE } else { READ };
    CanFrame::new(master_id, &[s[0], s[1], cmd, r.register, v[0], v[1], v[2], v[3]])
}
