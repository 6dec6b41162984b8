//! A Damiao (MIT-mode, OpenArm-style) follower behind the [`Arm`] trait:
//! one MIT command per motor each period, one reply back from each; the
//! motors' own MIT ranges read from their registers on connect.

use std::sync::atomic::AtomicU64;
use std::time::Duration;

use foresight_runtime::clock::now_ns;

use super::arms::{drain, log_sparse, note_bad, FEEDBACK_TIMEOUT_NS};
use super::damiao::{self, MotorModel};
use super::damiao_registers;
use super::{BusCounters, CanBus, CanError, CanEvent, CanFrame, CanSettings, DecodeError};
use crate::arm::{Arm, ArmReading, TorqueError};
use crate::calibration::Calibration;
use crate::safety::JointLimits;

/// One Damiao motor of an arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DamiaoJoint {
    pub slave_id: u32,
    pub master_id: u32,
    pub model: MotorModel,
    pub kp: f32,
    pub kd: f32,
}

/// An arm of Damiao motors in MIT mode (OpenArm-style): each command is a
/// position target with the joint's stiffness and damping; each motor
/// answers with its state.
pub struct DamiaoArm {
    bus: CanBus,
    joints: Vec<DamiaoJoint>,
    cal: Calibration,
    limits: JointLimits,
    q: Vec<f32>,
    dq: Vec<f32>,
    tau: Vec<f32>,
    seen_ns: Vec<u64>,
    motor_fault: Vec<Option<damiao::MotorState>>,
    fault: Option<String>,
    clamped: AtomicU64,
    /// Each motor's MIT ranges, as it reported them (else its model's table).
    ranges: Vec<damiao::MitRanges>,
}

/// How long connecting waits for the motors' answers to register reads.
const REGISTER_WAIT: Duration = Duration::from_millis(300);

/// Each motor's MIT ranges from its PMAX/VMAX/TMAX registers: the model
/// tables in circulation disagree (DM4340: 8 rad/s in the vendor's, 10 in
/// others), and a command packed over the wrong range moves the joint to
/// the wrong place. A motor that does not answer keeps its model's table.
fn read_mit_ranges(bus: &CanBus, joints: &[DamiaoJoint]) -> Result<Vec<damiao::MitRanges>, CanError> {
    use damiao_registers::{rid, Management};
    for j in joints {
        for register in [rid::PMAX, rid::VMAX, rid::TMAX] {
            let slave_id = j.slave_id as u16;
            bus.send(&damiao_registers::encode(&Management::ReadRegister { slave_id, register }))?;
        }
    }
    let mut got: Vec<[Option<f32>; 3]> = vec![[None; 3]; joints.len()];
    let deadline = now_ns() + REGISTER_WAIT.as_nanos() as u64;
    while got.iter().any(|g| g.iter().any(Option::is_none)) {
        let left = deadline.saturating_sub(now_ns());
        if left == 0 {
            break;
        }
        let Some(CanEvent::Frame { frame, .. }) = bus.recv_timeout(Duration::from_nanos(left)) else { continue };
        let Some(r) = damiao_registers::register_reply(&frame) else { continue };
        let Some(j) = joints.iter().position(|j| j.master_id == frame.id && j.slave_id == u32::from(r.slave_id)) else {
            continue;
        };
        let k = match r.register {
            rid::PMAX => 0,
            rid::VMAX => 1,
            rid::TMAX => 2,
            _ => continue,
        };
        got[j][k] = Some(r.value.as_f64() as f32);
    }
    Ok(joints
        .iter()
        .zip(&got)
        .map(|(j, g)| {
            let table = j.model.ranges();
            let [Some(p_max), Some(v_max), Some(t_max)] = *g else {
                tracing::info!(
                    "motor {:#04x}: no answer to register reads; using the {} table (±{} rad, ±{} rad/s, ±{} N·m)",
                    j.slave_id,
                    j.model.name(),
                    table.p_max,
                    table.v_max,
                    table.t_max
                );
                return table;
            };
            let motor = damiao::MitRanges { p_max, v_max, t_max };
            if motor != table {
                tracing::warn!(
                    "motor {:#04x}: its registers say ±{p_max} rad, ±{v_max} rad/s, ±{t_max} N·m; the {} table says ±{} rad, ±{} rad/s, ±{} N·m; using the motor's",
                    j.slave_id,
                    j.model.name(),
                    table.p_max,
                    table.v_max,
                    table.t_max
                );
            }
            motor
        })
        .collect())
}

impl DamiaoArm {
    pub fn connect(settings: &CanSettings, joints: Vec<DamiaoJoint>, cal: Calibration) -> Result<Self, CanError> {
        let bus = CanBus::open(settings)?;
        let ranges = read_mit_ranges(&bus, &joints)?;
        for j in &joints {
            bus.send(&damiao::control_frame(j.slave_id, damiao::Control::Enable))?;
        }
        let n = joints.len();
        let limits = cal.limits();
        Ok(Self {
            bus,
            joints,
            cal,
            limits,
            q: vec![0.0; n],
            dq: vec![0.0; n],
            tau: vec![0.0; n],
            seen_ns: vec![0; n],
            motor_fault: vec![None; n],
            fault: None,
            clamped: AtomicU64::new(0),
            ranges,
        })
    }

    /// Connected with zero stiffness and damping: the motors answer every
    /// command but hold nothing, so an operator can move the arm by hand.
    pub fn connect_limp(settings: &CanSettings, joints: Vec<DamiaoJoint>, cal: Calibration) -> Result<Self, CanError> {
        let limp = joints.into_iter().map(|j| DamiaoJoint { kp: 0.0, kd: 0.0, ..j }).collect();
        Self::connect(settings, limp, cal)
    }

    /// Each motor's MIT ranges in use (reported by the motor, else its model's table).
    pub fn mit_ranges(&self) -> &[damiao::MitRanges] {
        &self.ranges
    }

    pub fn bus(&self) -> &CanBus {
        &self.bus
    }

    /// When each motor's last reply arrived, ns (0: none yet).
    pub fn reply_times_ns(&self) -> &[u64] {
        &self.seen_ns
    }

    /// Commands that the motors' ranges had to clamp.
    pub fn clamped(&self) -> u64 {
        self.clamped.load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl Arm for DamiaoArm {
    fn limits(&self) -> &JointLimits {
        &self.limits
    }

    fn command(&mut self, target: &[f32]) {
        let raw = self.cal.to_raw(target);
        let mut frames = Vec::with_capacity(self.joints.len());
        for (j, joint) in self.joints.iter().enumerate() {
            let cmd = damiao::MitCommand { q: raw[j], dq: 0.0, kp: joint.kp, kd: joint.kd, tau: 0.0 };
            if cmd.out_of_range_in(self.ranges[j]) {
                BusCounters::bump(&self.clamped);
            }
            frames.push(damiao::encode_mit_in(joint.slave_id, self.ranges[j], &cmd));
        }
        if let Err(e) = self.bus.send_all(&frames) {
            log_sparse(&self.bus.counters().send_failures, || e.to_string());
            self.fault = Some(e.message);
        }
    }

    fn read(&mut self, now_ns: u64) -> ArmReading {
        let Self { bus, joints, q, dq, tau, seen_ns, motor_fault, ranges, .. } = self;
        let error = drain(bus, |frame, at| {
            let Some(j) = joints.iter().position(|m| m.master_id == frame.id) else {
                if DecodeError::check_data_frame(frame).is_ok() {
                    note_bad(bus, frame, &DecodeError::UnknownId { id: frame.id });
                }
                return;
            };
            match damiao::decode_reply_in(ranges[j], frame) {
                Ok(r) => {
                    (q[j], dq[j], tau[j], seen_ns[j]) = (r.q, r.dq, r.tau, at);
                    motor_fault[j] = r.state.is_fault().then_some(r.state);
                }
                Err(e) => note_bad(bus, frame, &e),
            }
        });
        self.fault = if let Some(e) = error {
            Some(format!("bus error: {e}"))
        } else if let Some(j) =
            (0..self.joints.len()).find(|&j| now_ns.saturating_sub(self.seen_ns[j]) > FEEDBACK_TIMEOUT_NS)
        {
            Some(format!(
                "motor {:#04x} has not answered for over {} ms",
                self.joints[j].slave_id,
                FEEDBACK_TIMEOUT_NS / 1_000_000
            ))
        } else {
            self.motor_fault
                .iter()
                .enumerate()
                .find_map(|(j, s)| s.map(|s| format!("motor {:#04x} reports {s:?}", self.joints[j].slave_id)))
        };
        ArmReading {
            position: self.cal.to_joint(&self.q),
            velocity: self.cal.to_joint_rate(&self.dq),
            effort: self.cal.to_joint_rate(&self.tau),
        }
    }

    fn fault(&self) -> Option<String> {
        self.fault.clone()
    }

    fn bus_counters(&self) -> Option<crate::arm::ArmBusCounters> {
        Some(crate::arm::ArmBusCounters::Can(self.bus.counters().snapshot()))
    }

    fn torque_off(&mut self) -> Result<(), TorqueError> {
        let frames: Vec<CanFrame> =
            self.joints.iter().map(|j| damiao::control_frame(j.slave_id, damiao::Control::Disable)).collect();
        Ok(self.bus.send_all(&frames)?)
    }

    fn torque_on_here(&mut self) -> Result<(), TorqueError> {
        let frames: Vec<CanFrame> =
            self.joints.iter().map(|j| damiao::control_frame(j.slave_id, damiao::Control::Enable)).collect();
        self.bus.send_all(&frames)?;
        let here = self.cal.to_joint(&self.q);
        self.command(&here);
        Ok(())
    }
}
