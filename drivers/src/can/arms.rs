//! CAN arms as the control loop sees them: a Piper follower behind the
//! [`Arm`] trait and a Piper leader that yields a joint reading each time
//! the arm has sent a full set of joints (the Damiao follower is in
//! `damiao_arm.rs`), and what both kinds share to read a bus.
//!
//! Anything wrong on the bus (unknown ids, short frames, error frames, a
//! device that stops answering, a dead adapter) is counted and logged, and
//! shows as [`Arm::fault`]; the node holds the arm and tells the app.

use std::sync::atomic::AtomicU64;
use std::time::Duration;

use foresight_runtime::clock::now_ns;

use super::piper::{self, GripperFeedback, Message};
use super::{BusCounters, CanBus, CanError, CanEvent, CanFrame, CanSettings, DecodeError};
use crate::arm::{Arm, ArmReading, TorqueError};
use crate::calibration::Calibration;
use crate::safety::JointLimits;

/// Feedback older than this means the device stopped answering.
pub const FEEDBACK_TIMEOUT_NS: u64 = 100_000_000;

/// Logs the 1st, 2nd, 4th, 8th… occurrence: visible, never a flood.
pub(super) fn log_sparse(counter: &AtomicU64, what: impl FnOnce() -> String) {
    let n = counter.load(std::sync::atomic::Ordering::Relaxed);
    if n.is_power_of_two() {
        tracing::warn!("{} (seen {n} times)", what());
    }
}

/// Counts a frame the protocol could not read.
pub(super) fn note_bad(bus: &CanBus, frame: &CanFrame, err: &DecodeError) {
    let c = bus.counters();
    let counter = match err {
        DecodeError::UnknownId { .. } => &c.unknown_ids,
        DecodeError::WrongLength { .. } | DecodeError::Checksum { .. } | DecodeError::UnknownCode { .. } => {
            &c.malformed
        }
        DecodeError::ErrorFrame { .. } => &c.error_frames,
        DecodeError::Remote { .. } => &c.unknown_ids,
    };
    // Error frames are counted by the bus already.
    if !matches!(err, DecodeError::ErrorFrame { .. }) {
        BusCounters::bump(counter);
    }
    log_sparse(counter, || format!("{}: ignoring {frame}: {err}", bus.name()));
}

/// Joint positions of a Piper (6 joints + gripper stroke, raw units).
#[derive(Debug, Clone, Default)]
struct PiperFeedback {
    q: [f32; 7],
    dq: [f32; 7],
    effort: [f32; 7],
    /// Bits 0–2: joint frames seen; bit 3: gripper seen.
    seen: u8,
    last_ns: u64,
    status: Option<piper::Status>,
    gripper_status: u8,
    /// Fault bits each joint driver last reported (0x261–0x266).
    driver_faults: [u8; 6],
}

impl PiperFeedback {
    const ALL: u8 = 0b1111;

    fn apply(&mut self, m: &Message, at_ns: u64) -> bool {
        match *m {
            Message::JointFeedback(p) => {
                let j = (p.first_joint - 1) as usize;
                self.q[j] = p.positions_rad[0] as f32;
                self.q[j + 1] = p.positions_rad[1] as f32;
                self.seen |= 1 << (j / 2);
            }
            Message::GripperFeedback(g) => {
                self.q[6] = g.stroke_m as f32;
                self.effort[6] = g.effort_nm as f32;
                self.gripper_status = g.status;
                self.seen |= 1 << 3;
            }
            Message::HighSpeed(h) => {
                let j = (h.motor - 1) as usize;
                self.dq[j] = h.speed_rad_s as f32;
                // The vendor's current-to-torque factors (J1–3, J4–6).
                let k = if j < 3 { 1.18125 } else { 0.95844 };
                self.effort[j] = (h.current_a * k) as f32;
            }
            Message::Status(s) => self.status = Some(s),
            Message::LowSpeed(l) => {
                self.driver_faults[(l.motor - 1) as usize] = l.driver_status & piper::LowSpeed::FAULTS
            }
            // Read but not used: the pose comes from the joints.
            Message::EndPose(_) => {}
            _ => return false,
        }
        self.last_ns = at_ns;
        true
    }

    fn fault(&self, now: u64) -> Option<String> {
        if self.seen != Self::ALL {
            return Some("no joint feedback yet".into());
        }
        if now.saturating_sub(self.last_ns) > FEEDBACK_TIMEOUT_NS {
            return Some(format!("no feedback for {} ms", (now - self.last_ns) / 1_000_000));
        }
        if let Some(s) = self.status.filter(|s| s.arm_status.is_fault()) {
            return Some(format!("arm reports {}", s.arm_status.name()));
        }
        if let Some(j) = self.driver_faults.iter().position(|b| *b != 0) {
            return Some(format!("joint {} driver reports fault bits {:#04x}", j + 1, self.driver_faults[j]));
        }
        if self.gripper_status & GripperFeedback::FAULTS != 0 {
            return Some(format!("gripper reports fault bits {:#04x}", self.gripper_status & GripperFeedback::FAULTS));
        }
        None
    }
}

/// Drains a bus's events into `on_frame`; returns the last bus error.
pub(super) fn drain(bus: &CanBus, mut on_frame: impl FnMut(&CanFrame, u64)) -> Option<String> {
    let mut error = None;
    while let Some(event) = bus.try_recv() {
        match event {
            CanEvent::Frame { frame, received_ns } => on_frame(&frame, received_ns),
            CanEvent::BusError(e) => error = Some(e),
        }
    }
    error
}

/// How a Piper follower's joints are driven.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PiperControl {
    /// The arm controller's position loop (MOVE J, 0x155–0x157).
    MoveJ,
    /// Each joint driver's MIT loop (0x15A–0x15F): the target position at
    /// zero velocity and feed-forward torque, with these gains (J1…J6).
    Mit { kp: [f32; 6], kd: [f32; 6] },
}

/// A Piper follower in CAN control: MOVE J, or MIT per joint.
pub struct PiperArm {
    bus: CanBus,
    cal: Calibration,
    limits: JointLimits,
    feedback: PiperFeedback,
    fault: Option<String>,
    bus_error: Option<(String, u64)>,
    /// 0x151's speed, % of the arm's maximum.
    pub speed_percent: u8,
    control: PiperControl,
    commands: u64,
}

impl PiperArm {
    /// The vendor's limits with the gripper as a 7th joint, m.
    pub fn vendor_limits() -> JointLimits {
        let mut lower = piper::LOWER.to_vec();
        let mut upper = piper::UPPER.to_vec();
        lower.push(0.0);
        upper.push(piper::GRIPPER_MAX_M);
        JointLimits::new(lower, upper).expect("vendor limits are ordered")
    }

    /// Opens the bus, puts the arm in CAN control and enables its motors.
    pub fn connect(settings: &CanSettings, cal: Calibration) -> Result<Self, CanError> {
        let bus = CanBus::open(settings)?;
        bus.send(&piper::encode(&Message::MotionCtrl2(piper::MotionCtrl2::can_joint(100))))?;
        bus.send(&piper::encode(&Message::MotorEnable(piper::MotorEnable { motor: piper::ALL_MOTORS, enable: true })))?;
        let limits = cal.limits();
        Ok(Self {
            bus,
            cal,
            limits,
            feedback: PiperFeedback::default(),
            fault: None,
            bus_error: None,
            speed_percent: 100,
            control: PiperControl::MoveJ,
            commands: 0,
        })
    }

    /// Switches between MOVE J and MIT; the mode frame goes out with the next command.
    pub fn set_control(&mut self, control: PiperControl) {
        self.control = control;
        self.commands = 0;
    }

    pub fn control(&self) -> PiperControl {
        self.control
    }

    /// 0x151 for the current control: MIT mode is MOVE J's frame with `mit_mode = mit`.
    fn mode_frame(&self) -> CanFrame {
        let mut m = piper::MotionCtrl2::can_joint(self.speed_percent);
        if let PiperControl::Mit { .. } = self.control {
            m.mit_mode = piper::MitMode::Mit;
        }
        piper::encode(&Message::MotionCtrl2(m))
    }

    /// Every this many commands the mode frame (0x151) goes out again.
    const MODE_EVERY: u64 = 20;

    /// Waits until the arm has reported every joint once.
    pub fn wait_for_feedback(&mut self, timeout: Duration) -> Result<(), CanError> {
        let deadline = now_ns() + timeout.as_nanos() as u64;
        while now_ns() < deadline {
            self.read(now_ns());
            if self.feedback.seen == PiperFeedback::ALL {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Err(CanError {
            bus: self.bus.name().to_string(),
            message: format!(
                "no Piper feedback (0x2A5–0x2A8) within {} ms: is the arm powered, on this bus, and at its bitrate?",
                timeout.as_millis()
            ),
        })
    }

    pub fn bus(&self) -> &CanBus {
        &self.bus
    }
}

impl Arm for PiperArm {
    fn limits(&self) -> &JointLimits {
        &self.limits
    }

    fn command(&mut self, target: &[f32]) {
        let raw = self.cal.to_raw(target);
        let mut frames = Vec::with_capacity(8);
        // The mode frame now and then, not with every command: it only has
        // to win the arm back after a reset or an e-stop release.
        if self.commands.is_multiple_of(Self::MODE_EVERY) {
            frames.push(self.mode_frame());
        }
        self.commands += 1;
        match self.control {
            PiperControl::MoveJ => frames.extend(piper::joint_frames(true, &raw[..6])),
            PiperControl::Mit { kp, kd } => frames.extend((0..piper::JOINTS).map(|j| {
                piper::encode(&Message::JointMit(piper::JointMit {
                    joint: j as u8 + 1,
                    position_rad: f64::from(raw[j]),
                    velocity_rad_s: 0.0,
                    kp: f64::from(kp[j]),
                    kd: f64::from(kd[j]),
                    torque_nm: 0.0,
                }))
            })),
        }
        frames.push(piper::encode(&Message::GripperControl(piper::GripperControl {
            stroke_m: raw[6] as f64,
            effort_nm: 1.0,
            code: piper::GripperCode::Enable,
            set_zero: false,
        })));
        if let Err(e) = self.bus.send_all(&frames) {
            log_sparse(&self.bus.counters().send_failures, || e.to_string());
            self.bus_error = Some((e.message, now_ns()));
        }
    }

    fn read(&mut self, now_ns: u64) -> ArmReading {
        let (bus, feedback) = (&self.bus, &mut self.feedback);
        let error = drain(bus, |frame, at| match piper::decode(frame) {
            Ok(m) => {
                feedback.apply(&m, at);
            }
            Err(e) => note_bad(bus, frame, &e),
        });
        if let Some(e) = error {
            self.bus_error = Some((e, now_ns));
        }
        self.fault = self.feedback.fault(now_ns);
        if let Some((e, at)) = &self.bus_error {
            if self.feedback.last_ns <= *at {
                self.fault = Some(format!("bus error: {e}"));
            } else {
                self.bus_error = None;
            }
        }
        ArmReading {
            position: self.cal.to_joint(&self.feedback.q),
            velocity: self.cal.to_joint_rate(&self.feedback.dq),
            effort: self.cal.to_joint_rate(&self.feedback.effort),
        }
    }

    fn fault(&self) -> Option<String> {
        self.fault.clone()
    }

    fn bus_counters(&self) -> Option<crate::arm::ArmBusCounters> {
        Some(crate::arm::ArmBusCounters::Can(self.bus.counters().snapshot()))
    }

    fn torque_off(&mut self) -> Result<(), TorqueError> {
        let off = Message::MotorEnable(piper::MotorEnable { motor: piper::ALL_MOTORS, enable: false });
        Ok(self.bus.send(&piper::encode(&off))?)
    }

    fn torque_on_here(&mut self) -> Result<(), TorqueError> {
        let on = Message::MotorEnable(piper::MotorEnable { motor: piper::ALL_MOTORS, enable: true });
        self.bus.send(&piper::encode(&on))?;
        // The controller still holds the target from before: replace it with here.
        self.commands = 0;
        let here = self.cal.to_joint(&self.feedback.q);
        self.command(&here);
        Ok(())
    }
}

/// A leader reading: the joints, and when the last of their frames arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaderReading {
    pub position: Vec<f32>,
    pub received_ns: u64,
}

/// A Piper set to teaching input: an operator moves it by hand, and it sends
/// the control frames (0x155–0x157, 0x159) a follower would obey.
pub struct PiperLeader {
    bus: CanBus,
    cal: Calibration,
    q: [f32; 7],
    fresh: u8,
}

impl PiperLeader {
    pub fn connect(settings: &CanSettings, cal: Calibration) -> Result<Self, CanError> {
        let bus = CanBus::open(settings)?;
        let role = piper::LinkageConfig { role: piper::LinkageRole::Leader, ..Default::default() };
        bus.send(&piper::encode(&Message::LinkageConfig(role)))?;
        Ok(Self { bus, cal, q: [0.0; 7], fresh: 0 })
    }

    pub fn bus(&self) -> &CanBus {
        &self.bus
    }

    /// Waits up to `timeout` for a full set of joint frames.
    pub fn next(&mut self, timeout: Duration) -> Result<Option<LeaderReading>, String> {
        let deadline = now_ns() + timeout.as_nanos() as u64;
        loop {
            let left = deadline.saturating_sub(now_ns());
            let Some(event) = self.bus.recv_timeout(Duration::from_nanos(left)) else {
                return Ok(None);
            };
            let (frame, at) = match event {
                CanEvent::Frame { frame, received_ns } => (frame, received_ns),
                CanEvent::BusError(e) => return Err(e),
            };
            match piper::decode(&frame) {
                Ok(Message::JointControl(p)) => {
                    let j = (p.first_joint - 1) as usize;
                    self.q[j] = p.positions_rad[0] as f32;
                    self.q[j + 1] = p.positions_rad[1] as f32;
                    self.fresh |= 1 << (j / 2);
                }
                Ok(Message::GripperControl(g)) => self.q[6] = g.stroke_m as f32,
                Ok(_) => {}
                Err(e) => note_bad(&self.bus, &frame, &e),
            }
            if self.fresh == 0b111 {
                self.fresh = 0;
                return Ok(Some(LeaderReading { position: self.cal.to_joint(&self.q), received_ns: at }));
            }
        }
    }
}
