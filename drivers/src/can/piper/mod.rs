//! The AgileX Piper's CAN protocol (V2): feedback, motion and joint
//! commands, the gripper and leader ("teaching input") mode.
//!
//! Every frame is a standard id with 8 data bytes; multi-byte fields are
//! big-endian. Joints travel in 0.001°, the gripper stroke in 0.001 mm.

mod codes;
mod mit;

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

pub use codes::{ArmStatus, CtrlMode, EmergencyStop, GripperCode, LinkageRole, MitMode, MoveMode};
pub use mit::JointMit;

use super::{CanFrame, DecodeError};

pub mod ids {
    pub const MOTION_CTRL_1: u32 = 0x150;
    pub const MOTION_CTRL_2: u32 = 0x151;
    /// Joints 1–2, 3–4, 5–6.
    pub const JOINT_CTRL: [u32; 3] = [0x155, 0x156, 0x157];
    pub const GRIPPER_CTRL: u32 = 0x159;
    pub const STATUS: u32 = 0x2A1;
    /// End pose: x/y, z/rx, ry/rz.
    pub const END_POSE: [u32; 3] = [0x2A2, 0x2A3, 0x2A4];
    pub const JOINT_FEEDBACK: [u32; 3] = [0x2A5, 0x2A6, 0x2A7];
    pub const GRIPPER_FEEDBACK: u32 = 0x2A8;
    /// Motors 1–6: 0x251…0x256.
    pub const HIGH_SPEED_FIRST: u32 = 0x251;
    /// Motors 1–6: 0x261…0x266 (driver telemetry, ~40 Hz).
    pub const LOW_SPEED_FIRST: u32 = 0x261;
    pub const LINKAGE_CONFIG: u32 = 0x470;
    pub const MOTOR_ENABLE: u32 = 0x471;
}

/// Arm joints (the gripper comes after them, as a 7th joint in metres).
pub const JOINTS: usize = 6;
/// Joint limits from the vendor's SDK, rad (J2's upper limit is the SDK's 3.14, not π).
pub const LOWER: [f32; JOINTS] = [-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439];
#[allow(clippy::approx_constant)]
pub const UPPER: [f32; JOINTS] = [2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439];
/// Gripper stroke, m.
pub const GRIPPER_MAX_M: f32 = 0.07;
/// `0x471` motor number for the gripper, and for every motor.
pub const GRIPPER_MOTOR: u8 = 7;
pub const ALL_MOTORS: u8 = 0xFF;

/// 0x2A1: what the controller is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Status {
    pub ctrl_mode: CtrlMode,
    pub arm_status: ArmStatus,
    pub move_mode: MoveMode,
    pub teach_status: u8,
    /// The last motion reached its target.
    pub reached: bool,
    pub trajectory: u8,
    /// Bit j: joint j+1 is past its limit.
    pub limit_errors: u8,
    /// Bit j: joint j+1 does not answer its controller.
    pub comm_errors: u8,
}

/// Two joints of one frame: feedback 0x2A5–0x2A7 or control 0x155–0x157.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointPair {
    /// 1, 3 or 5.
    pub first_joint: u8,
    pub positions_rad: [f64; 2],
}

/// 0x2A8.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GripperFeedback {
    pub stroke_m: f64,
    pub effort_nm: f64,
    /// Bits 0–5: low voltage, motor over-temperature, over-current, driver
    /// over-temperature, sensor error, driver error; 6: enabled; 7: homed.
    pub status: u8,
}

impl GripperFeedback {
    pub const ENABLED: u8 = 1 << 6;
    pub const FAULTS: u8 = 0x3F;
}

/// 0x251–0x256: one joint motor's fast feedback.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HighSpeed {
    /// 1–6.
    pub motor: u8,
    pub speed_rad_s: f64,
    pub current_a: f64,
    pub position_rad: f64,
}

/// 0x2A2–0x2A4: the end effector's pose, two values a frame: pair 1 is
/// x, y (m); pair 2 z (m), rx (rad); pair 3 ry, rz (rad). The wire carries
/// 0.001 mm and 0.001°.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EndPose {
    /// 1, 2 or 3.
    pub pair: u8,
    pub values: [f64; 2],
}

/// 0x261–0x266: one joint driver's telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LowSpeed {
    /// 1–6.
    pub motor: u8,
    pub voltage_v: f64,
    pub driver_temp_c: i16,
    pub motor_temp_c: i8,
    /// Bits 0–5: low voltage, motor over-temperature, over-current, driver
    /// over-temperature, collision protection, driver error; 6: enabled;
    /// 7: stall protection.
    pub driver_status: u8,
    pub bus_current_a: f64,
}

impl LowSpeed {
    pub const ENABLED: u8 = 1 << 6;
    pub const FAULTS: u8 = 0x3F | 0x80;
}

/// 0x150.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionCtrl1 {
    pub emergency_stop: EmergencyStop,
    pub track_ctrl: u8,
    pub drag_teach: u8,
}

/// 0x151: control source and motion type; sent before joint commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionCtrl2 {
    pub ctrl_mode: CtrlMode,
    pub move_mode: MoveMode,
    /// 0–100 % of the maximum speed.
    pub speed_percent: u8,
    pub mit_mode: MitMode,
    pub residence_time: u8,
    pub installation: u8,
}

impl MotionCtrl2 {
    /// CAN control, joint motion at full speed: what a follower is sent.
    pub fn can_joint(speed_percent: u8) -> Self {
        Self { ctrl_mode: CtrlMode::Can, move_mode: MoveMode::J, speed_percent, ..Self::default() }
    }
}

/// 0x159.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GripperControl {
    pub stroke_m: f64,
    /// 0–5 N·m.
    pub effort_nm: f64,
    pub code: GripperCode,
    /// Make the current stroke the gripper's zero (0xAE).
    pub set_zero: bool,
}

/// 0x470: make an arm the leader (teaching input) or follower of a pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkageConfig {
    pub role: LinkageRole,
    pub feedback_offset: u8,
    pub ctrl_offset: u8,
    pub linkage_offset: u8,
}

/// 0x471.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotorEnable {
    /// 1–6 a joint, 7 the gripper, 0xFF all.
    pub motor: u8,
    pub enable: bool,
}

/// Every Piper frame this project reads or writes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "message", rename_all = "kebab-case")]
pub enum Message {
    Status(Status),
    JointFeedback(JointPair),
    GripperFeedback(GripperFeedback),
    HighSpeed(HighSpeed),
    EndPose(EndPose),
    LowSpeed(LowSpeed),
    MotionCtrl1(MotionCtrl1),
    MotionCtrl2(MotionCtrl2),
    JointControl(JointPair),
    GripperControl(GripperControl),
    LinkageConfig(LinkageConfig),
    MotorEnable(MotorEnable),
    JointMit(JointMit),
}

/// rad → the wire's 0.001°.
pub fn rad_to_mdeg(rad: f64) -> i32 {
    (rad * 180.0 / PI * 1000.0).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

pub fn mdeg_to_rad(mdeg: i32) -> f64 {
    mdeg as f64 / 1000.0 * PI / 180.0
}

fn scaled_i32(x: f64, per_unit: f64) -> i32 {
    (x * per_unit).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

fn scaled_i16(x: f64, per_unit: f64) -> i16 {
    (x * per_unit).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
}

fn scaled_u16(x: f64, per_unit: f64) -> u16 {
    (x * per_unit).round().clamp(0.0, u16::MAX as f64) as u16
}

fn i32_at(d: &[u8], at: usize) -> i32 {
    i32::from_be_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]])
}

fn i16_at(d: &[u8], at: usize) -> i16 {
    i16::from_be_bytes([d[at], d[at + 1]])
}

fn pair_index(ids: &[u32; 3], id: u32) -> Option<u8> {
    ids.iter().position(|&i| i == id).map(|k| 2 * k as u8 + 1)
}

/// Reads one frame. Anything else on the bus is an [`DecodeError::UnknownId`].
pub fn decode(frame: &CanFrame) -> Result<Message, DecodeError> {
    DecodeError::check_data_frame(frame)?;
    let id = frame.id;
    let known = id == ids::STATUS
        || ids::JOINT_FEEDBACK.contains(&id)
        || id == ids::GRIPPER_FEEDBACK
        || (ids::HIGH_SPEED_FIRST..ids::HIGH_SPEED_FIRST + 6).contains(&id)
        || (ids::LOW_SPEED_FIRST..ids::LOW_SPEED_FIRST + 6).contains(&id)
        || ids::END_POSE.contains(&id)
        || id == ids::MOTION_CTRL_1
        || id == ids::MOTION_CTRL_2
        || ids::JOINT_CTRL.contains(&id)
        || id == ids::GRIPPER_CTRL
        || id == ids::LINKAGE_CONFIG
        || id == ids::MOTOR_ENABLE
        || (mit::FIRST_ID..mit::FIRST_ID + 6).contains(&id);
    if frame.extended || !known {
        return Err(DecodeError::UnknownId { id });
    }
    if frame.len != 8 {
        return Err(DecodeError::WrongLength { id, expected: 8, got: frame.len });
    }
    let d = frame.bytes();
    let pair =
        |first_joint| JointPair { first_joint, positions_rad: [mdeg_to_rad(i32_at(d, 0)), mdeg_to_rad(i32_at(d, 4))] };
    Ok(match id {
        ids::STATUS => Message::Status(Status {
            ctrl_mode: CtrlMode::from_u8(d[0]),
            arm_status: ArmStatus::from_u8(d[1]),
            move_mode: MoveMode::from_u8(d[2]),
            teach_status: d[3],
            reached: d[4] == 0,
            trajectory: d[5],
            limit_errors: d[6],
            comm_errors: d[7],
        }),
        ids::GRIPPER_FEEDBACK => Message::GripperFeedback(GripperFeedback {
            stroke_m: i32_at(d, 0) as f64 / 1e6,
            effort_nm: i16_at(d, 4) as f64 / 1e3,
            status: d[6],
        }),
        ids::MOTION_CTRL_1 => Message::MotionCtrl1(MotionCtrl1 {
            emergency_stop: EmergencyStop::from_u8(d[0]),
            track_ctrl: d[1],
            drag_teach: d[2],
        }),
        ids::MOTION_CTRL_2 => Message::MotionCtrl2(MotionCtrl2 {
            ctrl_mode: CtrlMode::from_u8(d[0]),
            move_mode: MoveMode::from_u8(d[1]),
            speed_percent: d[2],
            mit_mode: MitMode::from_u8(d[3]),
            residence_time: d[4],
            installation: d[5],
        }),
        ids::GRIPPER_CTRL => Message::GripperControl(GripperControl {
            stroke_m: i32_at(d, 0) as f64 / 1e6,
            effort_nm: u16::from_be_bytes([d[4], d[5]]) as f64 / 1e3,
            code: GripperCode::from_u8(d[6]),
            set_zero: d[7] == 0xAE,
        }),
        ids::LINKAGE_CONFIG => Message::LinkageConfig(LinkageConfig {
            role: LinkageRole::from_u8(d[0]),
            feedback_offset: d[1],
            ctrl_offset: d[2],
            linkage_offset: d[3],
        }),
        ids::MOTOR_ENABLE => Message::MotorEnable(MotorEnable { motor: d[0], enable: d[1] == 0x02 }),
        id if ids::JOINT_FEEDBACK.contains(&id) => {
            Message::JointFeedback(pair(pair_index(&ids::JOINT_FEEDBACK, id).expect("checked")))
        }
        id if ids::END_POSE.contains(&id) => {
            let pair = (ids::END_POSE.iter().position(|&i| i == id).expect("checked") + 1) as u8;
            // Pair 1 is two lengths, pair 3 two angles, pair 2 one of each.
            let scale = |k: usize, raw: i32| {
                if pair == 1 || (pair == 2 && k == 0) {
                    raw as f64 / 1e6
                } else {
                    mdeg_to_rad(raw)
                }
            };
            Message::EndPose(EndPose { pair, values: [scale(0, i32_at(d, 0)), scale(1, i32_at(d, 4))] })
        }
        id if (ids::LOW_SPEED_FIRST..ids::LOW_SPEED_FIRST + 6).contains(&id) => Message::LowSpeed(LowSpeed {
            motor: (id - ids::LOW_SPEED_FIRST + 1) as u8,
            voltage_v: u16::from_be_bytes([d[0], d[1]]) as f64 / 10.0,
            driver_temp_c: i16_at(d, 2),
            motor_temp_c: d[4] as i8,
            driver_status: d[5],
            bus_current_a: u16::from_be_bytes([d[6], d[7]]) as f64 / 1e3,
        }),
        id if ids::JOINT_CTRL.contains(&id) => {
            Message::JointControl(pair(pair_index(&ids::JOINT_CTRL, id).expect("checked")))
        }
        id if (mit::FIRST_ID..mit::FIRST_ID + 6).contains(&id) => Message::JointMit(JointMit::from_bytes(id, d)?),
        id => Message::HighSpeed(HighSpeed {
            motor: (id - ids::HIGH_SPEED_FIRST + 1) as u8,
            speed_rad_s: i16_at(d, 0) as f64 / 1e3,
            current_a: i16_at(d, 2) as f64 / 1e3,
            position_rad: i32_at(d, 4) as f64 / 1e3,
        }),
    })
}

/// Writes one frame. Panics on a joint pair or motor number the protocol
/// has no id for (1/3/5 and 1–6): callers build those from indices.
pub fn encode(message: &Message) -> CanFrame {
    let mut d = [0u8; 8];
    let pair_id = |ids: &[u32; 3], p: &JointPair| {
        assert!(matches!(p.first_joint, 1 | 3 | 5), "joint pairs start at joint 1, 3 or 5");
        ids[(p.first_joint / 2) as usize]
    };
    let put_pair = |d: &mut [u8; 8], p: &JointPair| {
        d[..4].copy_from_slice(&rad_to_mdeg(p.positions_rad[0]).to_be_bytes());
        d[4..].copy_from_slice(&rad_to_mdeg(p.positions_rad[1]).to_be_bytes());
    };
    let id = match message {
        Message::Status(s) => {
            d = [
                s.ctrl_mode.to_u8(),
                s.arm_status.to_u8(),
                s.move_mode.to_u8(),
                s.teach_status,
                u8::from(!s.reached),
                s.trajectory,
                s.limit_errors,
                s.comm_errors,
            ];
            ids::STATUS
        }
        Message::JointFeedback(p) => {
            put_pair(&mut d, p);
            pair_id(&ids::JOINT_FEEDBACK, p)
        }
        Message::JointControl(p) => {
            put_pair(&mut d, p);
            pair_id(&ids::JOINT_CTRL, p)
        }
        Message::GripperFeedback(g) => {
            d[..4].copy_from_slice(&scaled_i32(g.stroke_m, 1e6).to_be_bytes());
            d[4..6].copy_from_slice(&scaled_i16(g.effort_nm, 1e3).to_be_bytes());
            d[6] = g.status;
            ids::GRIPPER_FEEDBACK
        }
        Message::HighSpeed(h) => {
            assert!((1..=6).contains(&h.motor), "Piper motors are 1–6");
            d[..2].copy_from_slice(&scaled_i16(h.speed_rad_s, 1e3).to_be_bytes());
            d[2..4].copy_from_slice(&scaled_i16(h.current_a, 1e3).to_be_bytes());
            d[4..].copy_from_slice(&scaled_i32(h.position_rad, 1e3).to_be_bytes());
            ids::HIGH_SPEED_FIRST + h.motor as u32 - 1
        }
        Message::EndPose(e) => {
            assert!(matches!(e.pair, 1..=3), "end-pose pairs are 1–3");
            for k in 0..2 {
                let raw = if e.pair == 1 || (e.pair == 2 && k == 0) {
                    scaled_i32(e.values[k], 1e6)
                } else {
                    rad_to_mdeg(e.values[k])
                };
                d[4 * k..4 * k + 4].copy_from_slice(&raw.to_be_bytes());
            }
            ids::END_POSE[e.pair as usize - 1]
        }
        Message::LowSpeed(l) => {
            assert!((1..=6).contains(&l.motor), "Piper motors are 1–6");
            d[..2].copy_from_slice(&scaled_u16(l.voltage_v, 10.0).to_be_bytes());
            d[2..4].copy_from_slice(&l.driver_temp_c.to_be_bytes());
            d[4] = l.motor_temp_c as u8;
            d[5] = l.driver_status;
            d[6..].copy_from_slice(&scaled_u16(l.bus_current_a, 1e3).to_be_bytes());
            ids::LOW_SPEED_FIRST + l.motor as u32 - 1
        }
        Message::MotionCtrl1(m) => {
            d[..3].copy_from_slice(&[m.emergency_stop.to_u8(), m.track_ctrl, m.drag_teach]);
            ids::MOTION_CTRL_1
        }
        Message::MotionCtrl2(m) => {
            d[..6].copy_from_slice(&[
                m.ctrl_mode.to_u8(),
                m.move_mode.to_u8(),
                m.speed_percent.min(100),
                m.mit_mode.to_u8(),
                m.residence_time,
                m.installation,
            ]);
            ids::MOTION_CTRL_2
        }
        Message::GripperControl(g) => {
            d[..4].copy_from_slice(&scaled_i32(g.stroke_m, 1e6).to_be_bytes());
            d[4..6].copy_from_slice(&scaled_u16(g.effort_nm.min(5.0), 1e3).to_be_bytes());
            d[6] = g.code.to_u8();
            d[7] = if g.set_zero { 0xAE } else { 0 };
            ids::GRIPPER_CTRL
        }
        Message::LinkageConfig(l) => {
            d[..4].copy_from_slice(&[l.role.to_u8(), l.feedback_offset, l.ctrl_offset, l.linkage_offset]);
            ids::LINKAGE_CONFIG
        }
        Message::MotorEnable(m) => {
            d[..2].copy_from_slice(&[m.motor, if m.enable { 0x02 } else { 0x01 }]);
            ids::MOTOR_ENABLE
        }
        Message::JointMit(m) => {
            d = m.to_bytes();
            m.id()
        }
    };
    CanFrame::new(id, &d)
}

/// The three frames that carry six joint positions (control or feedback).
pub fn joint_frames(control: bool, q: &[f32]) -> [CanFrame; 3] {
    std::array::from_fn(|k| {
        let p = JointPair { first_joint: 2 * k as u8 + 1, positions_rad: [q[2 * k] as f64, q[2 * k + 1] as f64] };
        encode(&if control { Message::JointControl(p) } else { Message::JointFeedback(p) })
    })
}

#[cfg(test)]
mod tests;
