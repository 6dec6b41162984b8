//! 0x15A–0x15F: one joint's MIT command, passed through the Piper's
//! controller to the joint's driver (after `MotionCtrl2` with `mit_mode =
//! mit`): position, velocity, stiffness, damping and torque, packed
//! 16/12/12/12/8 bits big-endian over fixed ranges, and a 4-bit checksum
//! (the XOR of bytes 0–6) under the torque's low nibble in byte 7.
//!
//! The ranges are those the vendor's SDK encodes with (its docs give ±18 N·m
//! for the torque, its encoder ±8; the encoder is what the joint reads).
//! The SDK lets a value outside its range wrap into other bits; here it is
//! clamped, and `can encode` refuses it.

use serde::{Deserialize, Serialize};

use super::super::DecodeError;

pub const FIRST_ID: u32 = 0x15A;

/// (lowest, highest, bits) of each field.
pub const POSITION: (f64, f64, u32) = (-12.5, 12.5, 16);
pub const VELOCITY: (f64, f64, u32) = (-45.0, 45.0, 12);
pub const KP: (f64, f64, u32) = (0.0, 500.0, 12);
pub const KD: (f64, f64, u32) = (-5.0, 5.0, 12);
pub const TORQUE: (f64, f64, u32) = (-8.0, 8.0, 8);

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointMit {
    /// 1–6.
    pub joint: u8,
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub kp: f64,
    pub kd: f64,
    pub torque_nm: f64,
}

/// The SDK's float → unsigned: `(x − lo) · (2^bits − 1) / span`, truncated;
/// `x` clamped into the range first.
fn to_uint(x: f64, (lo, hi, bits): (f64, f64, u32)) -> u32 {
    let x = if x.is_nan() { lo } else { x.clamp(lo, hi) };
    ((x - lo) * f64::from((1u32 << bits) - 1) / (hi - lo)) as u32
}

fn from_uint(u: u32, (lo, hi, bits): (f64, f64, u32)) -> f64 {
    f64::from(u) * (hi - lo) / f64::from((1u32 << bits) - 1) + lo
}

impl JointMit {
    /// The fields outside their wire ranges, named: `can encode` refuses them.
    pub fn out_of_range(&self) -> Vec<String> {
        let fields = [
            ("position_rad", self.position_rad, POSITION),
            ("velocity_rad_s", self.velocity_rad_s, VELOCITY),
            ("kp", self.kp, KP),
            ("kd", self.kd, KD),
            ("torque_nm", self.torque_nm, TORQUE),
        ];
        fields
            .iter()
            .filter(|(_, v, (lo, hi, _))| !(lo..=hi).contains(&v))
            .map(|(name, v, (lo, hi, _))| format!("{name} = {v} is outside {lo}…{hi}"))
            .collect()
    }

    pub fn id(&self) -> u32 {
        assert!((1..=6).contains(&self.joint), "Piper joints are 1–6");
        FIRST_ID + u32::from(self.joint) - 1
    }

    pub fn to_bytes(&self) -> [u8; 8] {
        let p = to_uint(self.position_rad, POSITION);
        let v = to_uint(self.velocity_rad_s, VELOCITY);
        let kp = to_uint(self.kp, KP);
        let kd = to_uint(self.kd, KD);
        let t = to_uint(self.torque_nm, TORQUE);
        let mut d = [
            (p >> 8) as u8,
            p as u8,
            (v >> 4) as u8,
            ((v & 0xF) << 4 | (kp >> 8) & 0xF) as u8,
            kp as u8,
            (kd >> 4) as u8,
            ((kd & 0xF) << 4 | (t >> 4) & 0xF) as u8,
            0,
        ];
        let crc = d[..7].iter().fold(0u8, |c, b| c ^ b) & 0x0F;
        d[7] = ((t & 0xF) << 4) as u8 | crc;
        d
    }

    pub fn from_bytes(id: u32, d: &[u8]) -> Result<Self, DecodeError> {
        let crc = d[..7].iter().fold(0u8, |c, b| c ^ b) & 0x0F;
        if d[7] & 0x0F != crc {
            return Err(DecodeError::Checksum { id, expected: crc, got: d[7] & 0x0F });
        }
        let w = |k: usize| u32::from(d[k]);
        let p = w(0) << 8 | w(1);
        let v = w(2) << 4 | w(3) >> 4;
        let kp = (w(3) & 0xF) << 8 | w(4);
        let kd = w(5) << 4 | w(6) >> 4;
        let t = (w(6) & 0xF) << 4 | w(7) >> 4;
        Ok(Self {
            joint: (id - FIRST_ID + 1) as u8,
            position_rad: from_uint(p, POSITION),
            velocity_rad_s: from_uint(v, VELOCITY),
            kp: from_uint(kp, KP),
            kd: from_uint(kd, KD),
            torque_nm: from_uint(t, TORQUE),
        })
    }
}
