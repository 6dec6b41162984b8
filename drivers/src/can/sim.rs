//! Simulated CAN devices that answer like the real ones, on a `virtual`
//! bus (which only connects buses inside one process: they
//! run on a thread of the process that drives them).
//!
//! - [`SimPiper`] as a follower: takes 0x151/0x471/0x155–0x157/0x159/0x150
//!   and, in MIT mode, 0x15A–0x15F; servoes within the vendor's limits and reports 0x2A1, 0x2A5–0x2A8 and
//!   0x251–0x256 at 200 Hz. End-pose (0x2A2–0x2A4) and driver-status
//!   (0x261–0x266) frames are not simulated.
//! - [`SimPiper`] as a leader: once set to teaching input (0x470 `FA`) it
//!   sends 0x151, 0x155–0x157 and 0x159 at 200 Hz while a scripted operator
//!   moves it.
//! - [`SimDamiao`]: motors in MIT mode, one reply per command or control
//!   frame, with a spring-damper joint behind each.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use foresight_runtime::clock::{now_ns, Ticker};

use super::damiao::{self, Control, MotorModel, MotorState, Reply};
use super::damiao_registers;
use super::piper::{self, ArmStatus, CtrlMode, EmergencyStop, GripperFeedback, LinkageRole, Message};
use super::{CanBus, CanError, CanEvent, CanFrame, CanSettings};

/// Faults a test (or a demo) can switch on in a running device.
#[derive(Debug, Default)]
pub struct SimFaults {
    /// The device stops sending anything (a motor that stops answering).
    pub silent: AtomicBool,
}

/// A simulated device's thread; stops when dropped.
pub struct SimDevice {
    stop: Arc<AtomicBool>,
    faults: Arc<SimFaults>,
    thread: Option<JoinHandle<()>>,
}

impl SimDevice {
    fn spawn(name: String, body: impl FnOnce(&AtomicBool, &SimFaults) + Send + 'static) -> Self {
        let (stop, faults) = (Arc::new(AtomicBool::new(false)), Arc::new(SimFaults::default()));
        let (s, f) = (stop.clone(), faults.clone());
        let thread = std::thread::Builder::new().name(name).spawn(move || body(&s, &f)).expect("spawning a thread");
        Self { stop, faults, thread: Some(thread) }
    }

    pub fn faults(&self) -> &Arc<SimFaults> {
        &self.faults
    }

    /// Makes the device go quiet (or speak again).
    pub fn set_silent(&self, silent: bool) {
        self.faults.silent.store(silent, Ordering::SeqCst);
    }
}

impl Drop for SimDevice {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// How the simulated operator moves a leader: phase-shifted sines over a
/// fraction of each joint's range.
#[derive(Debug, Clone, Copy)]
pub struct LeaderMotion {
    pub period_s: f64,
    pub amplitude: f64,
}

#[derive(Debug, Clone, Copy)]
pub enum PiperRole {
    Follower,
    Leader(LeaderMotion),
}

/// The joint (6) and gripper (1) positions a Piper would report.
fn operator_pose(motion: LeaderMotion, t: f64) -> [f32; 7] {
    let mut q = [0f32; 7];
    for (j, v) in q.iter_mut().enumerate() {
        let (lo, hi) = if j < piper::JOINTS {
            (piper::LOWER[j] as f64, piper::UPPER[j] as f64)
        } else {
            (0.0, piper::GRIPPER_MAX_M as f64)
        };
        let phase = std::f64::consts::TAU * (t / motion.period_s + j as f64 / 7.0);
        *v = (0.5 * (lo + hi) + motion.amplitude * 0.5 * (hi - lo) * phase.sin()) as f32;
    }
    q
}

/// One simulated Piper on `settings`' bus.
pub struct SimPiper;

impl SimPiper {
    pub const RATE_HZ: f64 = 200.0;
    /// Largest joint speed, rad/s (the arm's 180°/s).
    const MAX_SPEED: f32 = std::f32::consts::PI;
    const TAU_S: f32 = 0.03;

    pub fn spawn(settings: &CanSettings, role: PiperRole, initial: [f32; 7]) -> Result<SimDevice, CanError> {
        // With a reader thread: the device waits on a Rust channel, so its
        // 200 Hz schedule does not depend on when Python hands back the GIL.
        let bus = CanBus::open(settings)?;
        Ok(SimDevice::spawn(format!("sim-piper-{}", settings.channel), move |stop, faults| {
            let mut arm = PiperModel::new(initial);
            let mut ticker = Ticker::new(Self::RATE_HZ);
            let start = now_ns();
            while !stop.load(Ordering::SeqCst) {
                // Take commands until the next report is due.
                let wait = ticker.next_ns().saturating_sub(now_ns());
                if let Some(CanEvent::Frame { frame, .. }) = bus.recv_timeout(Duration::from_nanos(wait)) {
                    arm.on_frame(&frame);
                }
                if now_ns() < ticker.next_ns() {
                    continue;
                }
                ticker.wait_precise();
                let t = (now_ns() - start) as f64 / 1e9;
                let out = match role {
                    PiperRole::Follower => {
                        arm.advance(1.0 / Self::RATE_HZ as f32);
                        arm.feedback()
                    }
                    PiperRole::Leader(motion) if arm.leader => arm.leader_frames(operator_pose(motion, t)),
                    PiperRole::Leader(_) => Vec::new(),
                };
                if faults.silent.load(Ordering::SeqCst) {
                    continue;
                }
                // The virtual bus never fails; a real one would count it.
                let _ = bus.send_all(&out);
            }
        }))
    }
}

/// What a follower Piper's controller holds.
struct PiperModel {
    q: [f32; 7],
    dq: [f32; 7],
    target: [f32; 7],
    enabled: bool,
    ctrl_mode: CtrlMode,
    /// 0x151 last asked for MIT mode: 0x15A–0x15F move the joints.
    mit: bool,
    /// The last MIT stiffness per joint: 0 leaves the joint free.
    mit_kp: [f32; 6],
    estop: bool,
    over_limit: u8,
    leader: bool,
    ticks: u64,
}

impl PiperModel {
    fn new(initial: [f32; 7]) -> Self {
        Self {
            q: initial,
            dq: [0.0; 7],
            target: initial,
            enabled: false,
            ctrl_mode: CtrlMode::Standby,
            mit: false,
            mit_kp: [0.0; 6],
            estop: false,
            over_limit: 0,
            leader: false,
            ticks: 0,
        }
    }

    fn limits(j: usize) -> (f32, f32) {
        if j < piper::JOINTS {
            (piper::LOWER[j], piper::UPPER[j])
        } else {
            (0.0, piper::GRIPPER_MAX_M)
        }
    }

    fn set_target(&mut self, j: usize, v: f32) {
        let (lo, hi) = Self::limits(j);
        if v < lo || v > hi {
            self.over_limit |= 1 << j.min(7);
        }
        self.target[j] = v.clamp(lo, hi);
    }

    fn on_frame(&mut self, frame: &CanFrame) {
        let Ok(message) = piper::decode(frame) else { return };
        let moving = self.enabled && self.ctrl_mode == CtrlMode::Can && !self.estop;
        match message {
            Message::MotionCtrl2(m) => {
                self.ctrl_mode = m.ctrl_mode;
                self.mit = m.mit_mode == piper::MitMode::Mit;
            }
            Message::MotorEnable(m) => self.enabled = m.enable,
            Message::MotionCtrl1(m) => match m.emergency_stop {
                EmergencyStop::Stop => self.estop = true,
                EmergencyStop::Resume => self.estop = false,
                _ => {}
            },
            Message::LinkageConfig(l) => self.leader = l.role == LinkageRole::Leader,
            Message::JointControl(p) if moving => {
                let j = (p.first_joint - 1) as usize;
                self.set_target(j, p.positions_rad[0] as f32);
                self.set_target(j + 1, p.positions_rad[1] as f32);
            }
            Message::JointMit(m) if moving && self.mit => {
                let j = (m.joint - 1) as usize;
                self.set_target(j, m.position_rad as f32);
                self.mit_kp[j] = m.kp as f32;
            }
            Message::GripperControl(g) if moving => self.set_target(6, g.stroke_m as f32),
            _ => {}
        }
    }

    fn advance(&mut self, dt: f32) {
        let alpha = 1.0 - (-dt / SimPiper::TAU_S).exp();
        for j in 0..7 {
            // A free MIT joint stays put: there is no gravity here.
            let free = self.mit && j < piper::JOINTS && self.mit_kp[j] <= 0.0;
            let goal = if self.enabled && !self.estop && !free { self.target[j] } else { self.q[j] };
            let step = (alpha * (goal - self.q[j])).clamp(-SimPiper::MAX_SPEED * dt, SimPiper::MAX_SPEED * dt);
            self.q[j] += step;
            self.dq[j] = step / dt;
        }
    }

    fn feedback(&mut self) -> Vec<CanFrame> {
        let status = piper::Status {
            ctrl_mode: self.ctrl_mode,
            arm_status: if self.estop { ArmStatus::EStop } else { ArmStatus::Normal },
            move_mode: piper::MoveMode::J,
            reached: (0..7).all(|j| (self.q[j] - self.target[j]).abs() < 1e-3),
            limit_errors: std::mem::take(&mut self.over_limit) & 0x3F,
            ..Default::default()
        };
        let mut out = vec![piper::encode(&Message::Status(status))];
        out.extend(piper::joint_frames(false, &self.q[..6]));
        out.push(piper::encode(&Message::GripperFeedback(GripperFeedback {
            stroke_m: self.q[6] as f64,
            effort_nm: 0.0,
            status: if self.enabled { GripperFeedback::ENABLED } else { 0 },
        })));
        // Driver telemetry at a fifth of the rate, as the arm sends it.
        if self.ticks.is_multiple_of(5) {
            for j in 0..piper::JOINTS {
                out.push(piper::encode(&Message::LowSpeed(piper::LowSpeed {
                    motor: j as u8 + 1,
                    voltage_v: 24.0,
                    driver_temp_c: 35,
                    motor_temp_c: 30,
                    driver_status: if self.enabled { piper::LowSpeed::ENABLED } else { 0 },
                    bus_current_a: 0.1,
                })));
            }
        }
        self.ticks += 1;
        for j in 0..piper::JOINTS {
            out.push(piper::encode(&Message::HighSpeed(piper::HighSpeed {
                motor: j as u8 + 1,
                speed_rad_s: self.dq[j] as f64,
                current_a: 0.0,
                position_rad: self.q[j] as f64,
            })));
        }
        out
    }

    fn leader_frames(&mut self, pose: [f32; 7]) -> Vec<CanFrame> {
        self.q = pose;
        let mut out = vec![piper::encode(&Message::MotionCtrl2(piper::MotionCtrl2 {
            mit_mode: piper::MitMode::Mit,
            ..piper::MotionCtrl2::can_joint(100)
        }))];
        out.extend(piper::joint_frames(true, &pose[..6]));
        out.push(piper::encode(&Message::GripperControl(piper::GripperControl {
            stroke_m: pose[6] as f64,
            effort_nm: 1.0,
            code: piper::GripperCode::Enable,
            set_zero: false,
        })));
        out
    }
}

/// One Damiao motor on a simulated bus.
#[derive(Debug, Clone, Copy)]
pub struct SimMotor {
    pub slave_id: u32,
    pub master_id: u32,
    pub model: MotorModel,
    pub initial: f32,
    /// The MIT ranges its firmware holds (PMAX/VMAX/TMAX registers); None:
    /// the model's table. A motor set up otherwise rehearses a table that is wrong.
    pub ranges: Option<damiao::MitRanges>,
}

impl SimMotor {
    /// A chain of these models at rest: slave ids 1, 2, …, replies on 0x11, 0x12, …
    pub fn chain(models: &[MotorModel]) -> Vec<SimMotor> {
        (0..models.len() as u32)
            .map(|j| SimMotor {
                slave_id: j + 1,
                master_id: j + 0x11,
                model: models[j as usize],
                initial: 0.0,
                ranges: None,
            })
            .collect()
    }
}

pub struct SimDamiao;

impl SimDamiao {
    /// Rotor-side inertia and viscous friction of the simulated joints.
    const INERTIA: f32 = 0.02;
    const FRICTION: f32 = 0.05;
    const STEP_S: f32 = 0.001;

    pub fn spawn(settings: &CanSettings, motors: Vec<SimMotor>) -> Result<SimDevice, CanError> {
        let bus = CanBus::open_polled(settings)?;
        Ok(SimDevice::spawn(format!("sim-damiao-{}", settings.channel), move |stop, faults| {
            let mut joints: Vec<SimJoint> = motors.iter().map(|m| SimJoint::new(*m)).collect();
            let mut events = Vec::new();
            let mut last = now_ns();
            while !stop.load(Ordering::SeqCst) {
                bus.poll(Duration::from_millis(1), &mut events);
                let now = now_ns();
                let mut dt = (now - last) as f32 / 1e9;
                last = now;
                while dt > 0.0 {
                    let h = dt.min(Self::STEP_S);
                    joints.iter_mut().for_each(|m| m.step(h));
                    dt -= h;
                }
                for e in events.drain(..) {
                    let CanEvent::Frame { frame, .. } = e else { continue };
                    if frame.id == damiao_registers::MANAGEMENT_ID {
                        let Ok(m) = damiao_registers::decode(&frame) else { continue };
                        let reply = joints.iter_mut().find_map(|j| j.on_management(&m));
                        if let Some(reply) = reply.filter(|_| !faults.silent.load(Ordering::SeqCst)) {
                            let _ = bus.send(&reply);
                        }
                        continue;
                    }
                    let Some(m) = joints.iter_mut().find(|m| m.spec.slave_id == frame.id) else { continue };
                    if let Some(reply) = m.on_frame(&frame) {
                        if !faults.silent.load(Ordering::SeqCst) {
                            let _ = bus.send(&reply);
                        }
                    }
                }
            }
        }))
    }
}

struct SimJoint {
    spec: SimMotor,
    q: f32,
    dq: f32,
    zero: f32,
    enabled: bool,
    cmd: damiao::MitCommand,
}

impl SimJoint {
    fn new(spec: SimMotor) -> Self {
        let cmd = damiao::MitCommand { q: 0.0, dq: 0.0, kp: 0.0, kd: 0.0, tau: 0.0 };
        Self { spec, q: spec.initial, dq: 0.0, zero: 0.0, enabled: false, cmd }
    }

    fn step(&mut self, h: f32) {
        let tau = if self.enabled {
            let c = &self.cmd;
            c.kp * (c.q - (self.q - self.zero)) + c.kd * (c.dq - self.dq) + c.tau
        } else {
            0.0
        };
        let acc = (tau - SimDamiao::FRICTION * self.dq) / SimDamiao::INERTIA;
        self.dq += acc * h;
        self.q += self.dq * h;
    }

    fn on_frame(&mut self, frame: &CanFrame) -> Option<CanFrame> {
        match Control::from_frame(frame) {
            Some(Control::Enable) => self.enabled = true,
            Some(Control::Disable) => self.enabled = false,
            Some(Control::SetZero) => self.zero = self.q,
            Some(Control::ClearError) => {}
            None => {
                let cmd = damiao::decode_mit_in(self.ranges(), frame).ok()?;
                if self.enabled {
                    self.cmd = cmd;
                }
            }
        }
        let reply = Reply {
            motor: (self.spec.slave_id & 0xF) as u8,
            state: if self.enabled { MotorState::Enabled } else { MotorState::Disabled },
            q: self.q - self.zero,
            dq: self.dq,
            tau: 0.0,
            t_mos: 35,
            t_rotor: 32,
        };
        Some(damiao::encode_reply_in(self.spec.master_id, self.ranges(), &reply))
    }

    fn ranges(&self) -> damiao::MitRanges {
        self.spec.ranges.unwrap_or_else(|| self.spec.model.ranges())
    }

    /// A 0x7FF frame for this motor: register reads answered (the MIT
    /// ranges as the firmware holds them, other registers 0), writes echoed.
    fn on_management(&mut self, m: &damiao_registers::Management) -> Option<CanFrame> {
        use damiao_registers::{rid, Management, RegisterReply, RegisterValue};
        let (slave_id, register, written, value) = match *m {
            Management::ReadRegister { slave_id, register } => {
                let r = self.ranges();
                let value = match register {
                    rid::PMAX => RegisterValue::Float(r.p_max),
                    rid::VMAX => RegisterValue::Float(r.v_max),
                    rid::TMAX => RegisterValue::Float(r.t_max),
                    rid::MST_ID => RegisterValue::Integer(self.spec.master_id),
                    rid::ESC_ID => RegisterValue::Integer(self.spec.slave_id),
                    r if damiao_registers::holds_integer(r) => RegisterValue::Integer(0),
                    _ => RegisterValue::Float(0.0),
                };
                (slave_id, register, false, value)
            }
            Management::WriteRegister { slave_id, register, value } => (slave_id, register, true, value),
            Management::Store { .. } | Management::Refresh { .. } => return None,
        };
        if u32::from(slave_id) != self.spec.slave_id {
            return None;
        }
        let reply = RegisterReply { slave_id, written, register, value };
        Some(damiao_registers::encode_register_reply(self.spec.master_id, &reply))
    }
}
