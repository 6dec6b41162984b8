//! Damiao (DM) motors in MIT mode: enable/disable/zero frames, the packed
//! q/dq/kp/kd/τ command and the reply every command gets.
//!
//! A command goes to the motor's slave id; its reply comes back on the
//! motor's master id (OpenArm: slave 0x01…, master 0x11…). Values are
//! unsigned fixed-point over ranges that depend on the motor model.

use serde::Serialize;

use super::{CanFrame, DecodeError};

/// Motor models and their MIT ranges (±P rad, ±V rad/s, ±T N·m).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum MotorModel {
    DM4310,
    DM4310_48V,
    DM4340,
    DM4340_48V,
    DM6006,
    DM8006,
    DM8009,
    DM10010L,
    DM10010,
}

/// Symmetric ranges of one model's MIT fields.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitRanges {
    pub p_max: f32,
    pub v_max: f32,
    pub t_max: f32,
}

/// Gains are the same fixed-point on every model.
pub const KP_MAX: f32 = 500.0;
pub const KD_MAX: f32 = 5.0;

impl MotorModel {
    pub const ALL: [MotorModel; 9] = [
        Self::DM4310,
        Self::DM4310_48V,
        Self::DM4340,
        Self::DM4340_48V,
        Self::DM6006,
        Self::DM8006,
        Self::DM8009,
        Self::DM10010L,
        Self::DM10010,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::DM4310 => "DM4310",
            Self::DM4310_48V => "DM4310_48V",
            Self::DM4340 => "DM4340",
            Self::DM4340_48V => "DM4340_48V",
            Self::DM6006 => "DM6006",
            Self::DM8006 => "DM8006",
            Self::DM8009 => "DM8009",
            Self::DM10010L => "DM10010L",
            Self::DM10010 => "DM10010",
        }
    }

    pub fn parse(text: &str) -> Result<Self, UnknownModel> {
        Self::ALL
            .into_iter()
            .find(|m| m.name().eq_ignore_ascii_case(text))
            .ok_or_else(|| UnknownModel { text: text.to_string() })
    }

    /// The factory defaults of the MIT ranges (PMAX/VMAX/TMAX registers).
    pub fn ranges(self) -> MitRanges {
        let (p_max, v_max, t_max) = match self {
            Self::DM4310 => (12.5, 30.0, 10.0),
            Self::DM4310_48V => (12.5, 50.0, 10.0),
            Self::DM4340 => (12.5, 8.0, 28.0),
            Self::DM4340_48V => (12.5, 10.0, 28.0),
            Self::DM6006 => (12.5, 45.0, 20.0),
            Self::DM8006 => (12.5, 45.0, 40.0),
            Self::DM8009 => (12.5, 45.0, 54.0),
            Self::DM10010L => (12.5, 25.0, 200.0),
            Self::DM10010 => (12.5, 20.0, 200.0),
        };
        MitRanges { p_max, v_max, t_max }
    }
}

/// A motor model name that is not a Damiao model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown Damiao model `{text}`; known: {}", MotorModel::ALL.map(MotorModel::name).join(", "))]
pub struct UnknownModel {
    pub text: String,
}

/// `x` in `[lo, hi]` → an unsigned `bits`-wide integer, truncating like the
/// vendor's firmware examples. Out-of-range values saturate.
pub fn float_to_uint(x: f32, lo: f32, hi: f32, bits: u32) -> u16 {
    let top = ((1u32 << bits) - 1) as f32;
    let x = if x.is_nan() { 0.5 * (lo + hi) } else { x.clamp(lo, hi) };
    ((x - lo) * top / (hi - lo)) as u16
}

pub fn uint_to_float(v: u16, lo: f32, hi: f32, bits: u32) -> f32 {
    let top = ((1u32 << bits) - 1) as f32;
    v as f32 * (hi - lo) / top + lo
}

/// One MIT-mode command: τ = kp·(q − θ) + kd·(dq − θ̇) + τ_ff.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MitCommand {
    pub q: f32,
    pub dq: f32,
    pub kp: f32,
    pub kd: f32,
    pub tau: f32,
}

impl MitCommand {
    /// True when any field lies outside what the model can carry (it is
    /// saturated on the wire).
    pub fn out_of_range(&self, model: MotorModel) -> bool {
        self.out_of_range_in(model.ranges())
    }

    /// [`Self::out_of_range`] for the ranges a motor reported.
    pub fn out_of_range_in(&self, r: MitRanges) -> bool {
        let outside = |x: f32, lo: f32, hi: f32| x.is_nan() || x < lo || x > hi;
        outside(self.q, -r.p_max, r.p_max)
            || outside(self.dq, -r.v_max, r.v_max)
            || outside(self.kp, 0.0, KP_MAX)
            || outside(self.kd, 0.0, KD_MAX)
            || outside(self.tau, -r.t_max, r.t_max)
    }
}

/// Packs q (16 bits), dq, kp, kd, τ (12 bits each) big-endian into 8 bytes.
pub fn encode_mit(slave_id: u32, model: MotorModel, cmd: &MitCommand) -> CanFrame {
    encode_mit_in(slave_id, model.ranges(), cmd)
}

/// [`encode_mit`] over the ranges a motor reported (its PMAX/VMAX/TMAX registers).
pub fn encode_mit_in(slave_id: u32, r: MitRanges, cmd: &MitCommand) -> CanFrame {
    let q = float_to_uint(cmd.q, -r.p_max, r.p_max, 16);
    let dq = float_to_uint(cmd.dq, -r.v_max, r.v_max, 12);
    let kp = float_to_uint(cmd.kp, 0.0, KP_MAX, 12);
    let kd = float_to_uint(cmd.kd, 0.0, KD_MAX, 12);
    let tau = float_to_uint(cmd.tau, -r.t_max, r.t_max, 12);
    let data = [
        (q >> 8) as u8,
        q as u8,
        (dq >> 4) as u8,
        (((dq & 0xF) << 4) | (kp >> 8)) as u8,
        kp as u8,
        (kd >> 4) as u8,
        (((kd & 0xF) << 4) | (tau >> 8)) as u8,
        tau as u8,
    ];
    CanFrame::new(slave_id, &data)
}

/// Unpacks a MIT command (what a simulated motor and `can decode` read).
pub fn decode_mit(model: MotorModel, frame: &CanFrame) -> Result<MitCommand, DecodeError> {
    decode_mit_in(model.ranges(), frame)
}

pub fn decode_mit_in(r: MitRanges, frame: &CanFrame) -> Result<MitCommand, DecodeError> {
    let d = check_len(frame, 8)?;
    let q = u16::from_be_bytes([d[0], d[1]]);
    let dq = ((d[2] as u16) << 4) | (d[3] as u16 >> 4);
    let kp = (((d[3] & 0xF) as u16) << 8) | d[4] as u16;
    let kd = ((d[5] as u16) << 4) | (d[6] as u16 >> 4);
    let tau = (((d[6] & 0xF) as u16) << 8) | d[7] as u16;
    Ok(MitCommand {
        q: uint_to_float(q, -r.p_max, r.p_max, 16),
        dq: uint_to_float(dq, -r.v_max, r.v_max, 12),
        kp: uint_to_float(kp, 0.0, KP_MAX, 12),
        kd: uint_to_float(kd, 0.0, KD_MAX, 12),
        tau: uint_to_float(tau, -r.t_max, r.t_max, 12),
    })
}

/// The special frames: seven `FF` bytes and a command byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Control {
    Enable,
    Disable,
    SetZero,
    ClearError,
}

impl Control {
    fn code(self) -> u8 {
        match self {
            Control::Enable => 0xFC,
            Control::Disable => 0xFD,
            Control::SetZero => 0xFE,
            Control::ClearError => 0xFB,
        }
    }

    pub fn from_frame(frame: &CanFrame) -> Option<Control> {
        let d = frame.bytes();
        if d.len() != 8 || d[..7].iter().any(|b| *b != 0xFF) {
            return None;
        }
        [Control::Enable, Control::Disable, Control::SetZero, Control::ClearError]
            .into_iter()
            .find(|c| c.code() == d[7])
    }
}

/// A control frame to a motor in MIT mode (id offset 0).
pub fn control_frame(slave_id: u32, control: Control) -> CanFrame {
    CanFrame::new(slave_id, &[0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, control.code()])
}

/// The state nibble of a reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum MotorState {
    Disabled,
    Enabled,
    OverVoltage,
    UnderVoltage,
    OverCurrent,
    MosOverTemperature,
    CoilOverTemperature,
    CommunicationLost,
    Overload,
    Unknown(u8),
}

impl MotorState {
    pub fn from_code(code: u8) -> Self {
        match code {
            0x0 => Self::Disabled,
            0x1 => Self::Enabled,
            0x8 => Self::OverVoltage,
            0x9 => Self::UnderVoltage,
            0xA => Self::OverCurrent,
            0xB => Self::MosOverTemperature,
            0xC => Self::CoilOverTemperature,
            0xD => Self::CommunicationLost,
            0xE => Self::Overload,
            c => Self::Unknown(c),
        }
    }

    pub fn code(self) -> u8 {
        match self {
            Self::Disabled => 0x0,
            Self::Enabled => 0x1,
            Self::OverVoltage => 0x8,
            Self::UnderVoltage => 0x9,
            Self::OverCurrent => 0xA,
            Self::MosOverTemperature => 0xB,
            Self::CoilOverTemperature => 0xC,
            Self::CommunicationLost => 0xD,
            Self::Overload => 0xE,
            Self::Unknown(c) => c & 0xF,
        }
    }

    /// A fault the motor reports (not just "disabled").
    pub fn is_fault(self) -> bool {
        !matches!(self, Self::Disabled | Self::Enabled)
    }
}

/// A motor's answer to a command, on its master id.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Reply {
    /// Low 4 bits of the slave id.
    pub motor: u8,
    pub state: MotorState,
    pub q: f32,
    pub dq: f32,
    pub tau: f32,
    /// Driver MOSFET and rotor temperatures, °C.
    pub t_mos: u8,
    pub t_rotor: u8,
}

pub fn decode_reply(model: MotorModel, frame: &CanFrame) -> Result<Reply, DecodeError> {
    decode_reply_in(model.ranges(), frame)
}

pub fn decode_reply_in(r: MitRanges, frame: &CanFrame) -> Result<Reply, DecodeError> {
    let d = check_len(frame, 8)?;
    let q = u16::from_be_bytes([d[1], d[2]]);
    let dq = ((d[3] as u16) << 4) | (d[4] as u16 >> 4);
    let tau = (((d[4] & 0xF) as u16) << 8) | d[5] as u16;
    Ok(Reply {
        motor: d[0] & 0xF,
        state: MotorState::from_code(d[0] >> 4),
        q: uint_to_float(q, -r.p_max, r.p_max, 16),
        dq: uint_to_float(dq, -r.v_max, r.v_max, 12),
        tau: uint_to_float(tau, -r.t_max, r.t_max, 12),
        t_mos: d[6],
        t_rotor: d[7],
    })
}

/// What a (simulated) motor sends back.
pub fn encode_reply(master_id: u32, model: MotorModel, reply: &Reply) -> CanFrame {
    encode_reply_in(master_id, model.ranges(), reply)
}

pub fn encode_reply_in(master_id: u32, r: MitRanges, reply: &Reply) -> CanFrame {
    let q = float_to_uint(reply.q, -r.p_max, r.p_max, 16);
    let dq = float_to_uint(reply.dq, -r.v_max, r.v_max, 12);
    let tau = float_to_uint(reply.tau, -r.t_max, r.t_max, 12);
    let data = [
        (reply.state.code() << 4) | (reply.motor & 0xF),
        (q >> 8) as u8,
        q as u8,
        (dq >> 4) as u8,
        (((dq & 0xF) << 4) | (tau >> 8)) as u8,
        tau as u8,
        reply.t_mos,
        reply.t_rotor,
    ];
    CanFrame::new(master_id, &data)
}

fn check_len(frame: &CanFrame, want: u8) -> Result<&[u8], DecodeError> {
    if frame.len != want {
        return Err(DecodeError::WrongLength { id: frame.id, expected: want, got: frame.len });
    }
    Ok(frame.bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(f: &CanFrame) -> String {
        f.to_string()
    }

    #[test]
    fn zero_command_is_the_documented_midpoint_frame() {
        // q = dq = τ = 0 sit at the middle of their ranges; kp = kd = 0 at the bottom.
        let zero = MitCommand { q: 0.0, dq: 0.0, kp: 0.0, kd: 0.0, tau: 0.0 };
        assert_eq!(hex(&encode_mit(0x01, MotorModel::DM4310, &zero)), "001#7FFF7FF0000007FF");
    }

    #[test]
    fn packs_each_field_at_its_bits() {
        // DM4340: P 12.5, V 8, T 28. q = 12.5 → 0xFFFF; dq = −8 → 0x000;
        // kp = 500 → 0xFFF; kd = 5 → 0xFFF; τ = −28 → 0x000.
        let cmd = MitCommand { q: 12.5, dq: -8.0, kp: 500.0, kd: 5.0, tau: -28.0 };
        assert_eq!(hex(&encode_mit(0x02, MotorModel::DM4340, &cmd)), "002#FFFF000FFFFFF000");
        // kp = 10 → 10·4095/500 = 81.9 → 81 = 0x051 (truncated); kd = 1 → 819 = 0x333.
        let cmd = MitCommand { q: 0.0, dq: 0.0, kp: 10.0, kd: 1.0, tau: 0.0 };
        assert_eq!(hex(&encode_mit(0x03, MotorModel::DM8009, &cmd)), "003#7FFF7FF0513337FF");
        // q = −0.6, kp = 100, kd = 2 on a 12.5 rad motor: 79 DA 7F F3 33 66 67 FF.
        let cmd = MitCommand { q: -0.6, dq: 0.0, kp: 100.0, kd: 2.0, tau: 0.0 };
        assert_eq!(hex(&encode_mit(0x01, MotorModel::DM4310, &cmd)), "001#79DA7FF3336667FF");
    }

    #[test]
    fn command_round_trips_within_one_step() {
        for model in MotorModel::ALL {
            let r = model.ranges();
            let cmd = MitCommand { q: 1.234, dq: -0.5 * r.v_max, kp: 42.0, kd: 1.7, tau: 0.25 * r.t_max };
            let back = decode_mit(model, &encode_mit(7, model, &cmd)).unwrap();
            assert!((back.q - cmd.q).abs() <= 2.0 * r.p_max / 65535.0, "{model:?} q {back:?}");
            assert!((back.dq - cmd.dq).abs() <= 2.0 * r.v_max / 4095.0);
            assert!((back.kp - cmd.kp).abs() <= KP_MAX / 4095.0);
            assert!((back.kd - cmd.kd).abs() <= KD_MAX / 4095.0);
            assert!((back.tau - cmd.tau).abs() <= 2.0 * r.t_max / 4095.0);
        }
    }

    #[test]
    fn out_of_range_saturates_and_is_reported() {
        let cmd = MitCommand { q: 40.0, dq: 0.0, kp: 900.0, kd: 0.0, tau: f32::NAN };
        assert!(cmd.out_of_range(MotorModel::DM4310));
        let back = decode_mit(MotorModel::DM4310, &encode_mit(1, MotorModel::DM4310, &cmd)).unwrap();
        assert_eq!((back.q, back.kp), (12.5, 500.0));
        assert!(back.tau.abs() < 0.01, "NaN goes to the middle, not to an end: {}", back.tau);
    }

    #[test]
    fn control_frames() {
        assert_eq!(hex(&control_frame(0x01, Control::Enable)), "001#FFFFFFFFFFFFFFFC");
        assert_eq!(hex(&control_frame(0x01, Control::Disable)), "001#FFFFFFFFFFFFFFFD");
        assert_eq!(hex(&control_frame(0x01, Control::SetZero)), "001#FFFFFFFFFFFFFFFE");
        assert_eq!(hex(&control_frame(0x01, Control::ClearError)), "001#FFFFFFFFFFFFFFFB");
        for c in [Control::Enable, Control::Disable, Control::SetZero, Control::ClearError] {
            assert_eq!(Control::from_frame(&control_frame(4, c)), Some(c));
        }
        assert_eq!(Control::from_frame(&CanFrame::parse("001#7FFF7FF0000007FF").unwrap()), None);
    }

    #[test]
    fn reply_decodes_state_fields_and_temperatures() {
        // Motor 1 enabled, q = 0, dq = 0, τ = 0, 30 °C MOS, 28 °C rotor.
        let f = CanFrame::parse("011#117FFF7FF7FF1E1C").unwrap();
        let r = decode_reply(MotorModel::DM4310, &f).unwrap();
        assert_eq!((r.motor, r.state, r.t_mos, r.t_rotor), (1, MotorState::Enabled, 30, 28));
        assert!(r.q.abs() < 1e-3 && r.dq.abs() < 0.01 && r.tau.abs() < 0.01, "{r:?}");
        // Overcurrent on motor 3.
        let f = CanFrame::parse("013#A3FFFFFFFFFF5050").unwrap();
        let r = decode_reply(MotorModel::DM8009, &f).unwrap();
        assert_eq!((r.motor, r.state), (3, MotorState::OverCurrent));
        assert!(r.state.is_fault());
        assert_eq!((r.q, r.dq, r.tau), (12.5, 45.0, 54.0));
        // And back.
        assert_eq!(encode_reply(0x13, MotorModel::DM8009, &r), f);
    }

    #[test]
    fn short_frames_are_rejected_by_length() {
        let f = CanFrame::parse("011#117FFF").unwrap();
        assert_eq!(
            decode_reply(MotorModel::DM4310, &f).unwrap_err(),
            DecodeError::WrongLength { id: 0x11, expected: 8, got: 3 }
        );
    }

    #[test]
    fn models_parse_by_name() {
        assert_eq!(MotorModel::parse("dm4340").unwrap(), MotorModel::DM4340);
        assert!(MotorModel::parse("DM9999").unwrap_err().to_string().contains("DM4310"));
    }
}
