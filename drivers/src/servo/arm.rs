//! An arm of serial servos, one motor per joint, on one bus: a follower
//! (torque on, goals written each command) or a leader (torque off, read).
//!
//! A motor's ticks become radians about its centre (2048 of 4096 per turn);
//! the arm's calibration then applies its zero and direction:
//! `q = direction · (raw − zero_offset)`.

use std::f64::consts::TAU;

use super::bus::{BusError, Field, Protocol, Reply, ServoBus};
use super::{dynamixel, feetech};
use crate::arm::{Arm, ArmReading, TorqueError};
use crate::calibration::Calibration;
use crate::safety::JointLimits;

const CENTRE: f64 = 2048.0;
const TICKS_PER_TURN: f64 = 4096.0;

/// One joint's motor.
#[derive(Debug, Clone, PartialEq)]
pub struct ServoJoint {
    pub id: u8,
    /// `XM430-W350`, `STS3215`, …
    pub model: String,
    /// Dynamixel: current-based position mode with this current limit
    /// (ALOHA's follower grippers: they squeeze instead of stalling).
    pub current_limit: Option<u16>,
}

/// Where present current, velocity and position sit, read in one block.
struct Block {
    start: Field,
    /// Offset, size and (Feetech) sign bit of position, velocity and effort in the block.
    position: (usize, usize, u32),
    velocity: (usize, usize, u32),
    effort: (usize, usize, u32),
}

fn block(protocol: Protocol) -> Block {
    match protocol {
        // 126 current (2) · 128 velocity (4) · 132 position (4)
        Protocol::Dynamixel => Block {
            start: (dynamixel::table::PRESENT_CURRENT.0, 10),
            position: (6, 4, 0),
            velocity: (2, 4, 0),
            effort: (0, 2, 0),
        },
        // 56 position (2) · 58 speed (2) · 60 load (2)
        Protocol::Feetech => Block {
            start: (feetech::table::PRESENT_POSITION.0.into(), 6),
            position: (0, 2, feetech::table::SIGN_BIT_POSITION),
            velocity: (2, 2, feetech::table::SIGN_BIT_SPEED),
            effort: (4, 2, feetech::table::SIGN_BIT_LOAD),
        },
    }
}

pub struct ServoArm {
    bus: ServoBus,
    joints: Vec<ServoJoint>,
    ids: Vec<u8>,
    cal: Calibration,
    limits: JointLimits,
    last: ArmReading,
    fault: Option<String>,
}

impl ServoArm {
    /// Finds every motor (each must answer with its model's number), sets
    /// its operating mode, and turns torque on (`follower`) or off (a leader
    /// the operator moves by hand).
    pub fn open(
        mut bus: ServoBus,
        joints: Vec<ServoJoint>,
        cal: Calibration,
        follower: bool,
    ) -> Result<Self, BusError> {
        let port = bus.path().to_string();
        for (k, j) in joints.iter().enumerate() {
            let want = model_number(bus.protocol(), &j.model).ok_or_else(|| BusError::Status {
                port: port.clone(),
                id: j.id,
                what: format!("an unknown model `{}` in the setup (joint {k})", j.model),
            })?;
            if j.current_limit.is_some()
                && bus.protocol() == Protocol::Dynamixel
                && dynamixel::model_named(&j.model).is_some_and(|m| !m.current_control)
            {
                return Err(BusError::Status {
                    port,
                    id: j.id,
                    what: format!("a {} has no current control, so no `current_limit` (joint {k})", j.model),
                });
            }
            let got = bus.ping(j.id)?;
            if got != want {
                return Err(BusError::Status {
                    port,
                    id: j.id,
                    what: format!("model number {got}, the setup says {} ({want}) for joint {k}", j.model),
                });
            }
        }
        let ids = joints.iter().map(|j| j.id).collect();
        let limits = cal.limits();
        let n = joints.len();
        let mut arm = Self {
            bus,
            joints,
            ids,
            cal,
            limits,
            last: ArmReading { position: vec![0.0; n], velocity: vec![0.0; n], effort: vec![0.0; n] },
            fault: None,
        };
        arm.configure(follower)?;
        arm.read_now()?;
        Ok(arm)
    }

    fn configure(&mut self, follower: bool) -> Result<(), BusError> {
        let protocol = self.bus.protocol();
        let torque = protocol.torque_enable();
        for j in self.joints.clone() {
            // Modes are EEPROM: written with torque off.
            self.bus.write(j.id, torque, 0)?;
            if protocol == Protocol::Dynamixel {
                use dynamixel::table as t;
                let mode = match j.current_limit {
                    Some(limit) => {
                        self.bus.write(j.id, t::CURRENT_LIMIT, i64::from(limit))?;
                        t::MODE_CURRENT_BASED_POSITION
                    }
                    // Multi-turn: a wrist that turned past ±180° reads on.
                    None => t::MODE_EXTENDED_POSITION,
                };
                self.bus.write(j.id, t::OPERATING_MODE, i64::from(mode))?;
            }
        }
        if follower {
            self.configure_goals_and_torque()?;
        }
        Ok(())
    }

    /// The goal register may hold anything (the last session's goal, or
    /// where the arm was before it went limp): hold where the arm is before
    /// the torque comes on, so it does not jump.
    fn configure_goals_and_torque(&mut self) -> Result<(), BusError> {
        let protocol = self.bus.protocol();
        let sign = feetech::table::SIGN_BIT_POSITION;
        let here: Vec<(u8, i64)> = self
            .bus
            .sync_read(protocol.present_position(), &self.ids)?
            .iter()
            .map(|r| (r.id, protocol.position_raw(protocol.signed(&r.data, sign))))
            .collect();
        self.bus.sync_write(protocol.goal_position(), &here)?;
        for &id in &self.ids {
            self.bus.write(id, protocol.torque_enable(), 1)?;
        }
        Ok(())
    }

    pub fn bus(&self) -> &ServoBus {
        &self.bus
    }

    fn raw_to_ticks(&self, k: usize, q: f32) -> i64 {
        // The inverse of q = d·(raw − zero), with d = ±1.
        let raw = self.cal.direction[k] * q + self.cal.zero_offset[k];
        (CENTRE + f64::from(raw) * TICKS_PER_TURN / TAU).round() as i64
    }

    fn ticks_to_q(&self, k: usize, ticks: f64) -> f32 {
        let raw = ((ticks - CENTRE) * TAU / TICKS_PER_TURN) as f32;
        self.cal.direction[k] * (raw - self.cal.zero_offset[k])
    }

    fn read_now(&mut self) -> Result<(), BusError> {
        let protocol = self.bus.protocol();
        let b = block(protocol);
        let replies = self.bus.sync_read(b.start, &self.ids)?;
        for (k, r) in replies.iter().enumerate() {
            let field = |(at, size, sign): (usize, usize, u32)| protocol.signed(&r.data[at..at + size], sign);
            self.last.position[k] = self.ticks_to_q(k, field(b.position) as f64);
            // Ticks/s (Dynamixel: 0.229 rpm units) and the driver's effort unit, as the motor reports them.
            self.last.velocity[k] = field(b.velocity) as f32;
            self.last.effort[k] = field(b.effort) as f32;
        }
        self.check_alerts(&replies)
    }

    /// A reply with the error flag: find out what the motor reports.
    fn check_alerts(&mut self, replies: &[Reply]) -> Result<(), BusError> {
        let Some(r) = replies.iter().find(|r| r.error != 0) else { return Ok(()) };
        let what = match self.bus.protocol() {
            Protocol::Dynamixel => {
                let bits = self.bus.read(r.id, dynamixel::table::HARDWARE_ERROR_STATUS)?[0];
                dynamixel::hardware_errors(bits).join(", ")
            }
            Protocol::Feetech => feetech::errors(r.error).join(", "),
        };
        let k = self.ids.iter().position(|&id| id == r.id).unwrap_or(0);
        Err(BusError::Status { port: self.bus.path().to_string(), id: r.id, what: format!("{what} (joint {k})") })
    }
}

pub fn model_number(protocol: Protocol, model: &str) -> Option<u16> {
    match protocol {
        Protocol::Dynamixel => dynamixel::model_named(model).map(|m| m.number),
        Protocol::Feetech => model.eq_ignore_ascii_case("STS3215").then_some(feetech::STS3215_MODEL_NUMBER),
    }
}

impl Arm for ServoArm {
    fn limits(&self) -> &JointLimits {
        &self.limits
    }

    fn command(&mut self, target: &[f32]) {
        let protocol = self.bus.protocol();
        let goals: Vec<(u8, i64)> = (0..self.joints.len().min(target.len()))
            .map(|k| (self.ids[k], protocol.position_raw(self.raw_to_ticks(k, target[k]))))
            .collect();
        if let Err(e) = self.bus.sync_write(protocol.goal_position(), &goals) {
            self.fault = Some(e.to_string());
        }
    }

    fn read(&mut self, _now_ns: u64) -> ArmReading {
        self.fault = self.read_now().err().map(|e| e.to_string());
        self.last.clone()
    }

    fn fault(&self) -> Option<String> {
        self.fault.clone()
    }

    fn bus_counters(&self) -> Option<crate::arm::ArmBusCounters> {
        Some(crate::arm::ArmBusCounters::Servo(self.bus.counters()))
    }

    fn torque_off(&mut self) -> Result<(), TorqueError> {
        let torque = self.bus.protocol().torque_enable();
        // Motor by motor: one that does not answer must not keep the others stiff.
        let failed: Vec<BusError> =
            self.ids.clone().into_iter().filter_map(|id| self.bus.write(id, torque, 0).err()).collect();
        if failed.is_empty() {
            Ok(())
        } else {
            Err(TorqueError::Servo(failed))
        }
    }

    fn torque_on_here(&mut self) -> Result<(), TorqueError> {
        self.configure_goals_and_torque().map_err(|e| TorqueError::Servo(vec![e]))
    }
}
