//! Serial servo arms in the arm and leader nodes: the bus from the setup
//! (or a simulated chain of the listed motors behind a pty), the arm's
//! calibration, and for leaders the read-and-publish loop.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use foresight_drivers::calibration::Calibration;
use foresight_drivers::scripted::Waves;
use foresight_drivers::servo::{arm::model_number, Protocol, ServoArm, ServoBus, ServoJoint, SimMotor, SimulatedChain};
use foresight_drivers::{Arm, JointLimits};
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::ArmState;
use foresight_runtime::setup::{ArmDriver, ArmSpec, LeaderDriver, LeaderSpec, ServoBusSpec, ServoMotorSpec, Setup};

use super::can;
use crate::signals;

/// Ticks of a joint at `q` (identity calibration): 2048 at 0 rad, 4096 a turn.
fn ticks(q: f32) -> f64 {
    2048.0 + f64::from(q) * 4096.0 / std::f64::consts::TAU
}

struct Opened {
    chain: Option<SimulatedChain>,
    arm: ServoArm,
}

fn open(
    what: &str,
    protocol: Protocol,
    servo: &ServoBusSpec,
    servos: &[ServoMotorSpec],
    cal: Calibration,
    initial: &[f32],
    follower: bool,
) -> anyhow::Result<Opened> {
    let chain = if servo.simulate {
        let mut motors = Vec::new();
        for (m, &q) in servos.iter().zip(initial) {
            let number = model_number(protocol, &m.model)
                .with_context(|| format!("{what}: servo {}: unknown {protocol:?} model `{}`", m.id, m.model))?;
            motors.push(SimMotor::new(m.id, number, ticks(q)));
        }
        let chain =
            SimulatedChain::start(protocol, motors).with_context(|| format!("{what}: simulated servo chain"))?;
        tracing::info!("{what}: simulated {protocol:?} chain of {} motors on {}", servos.len(), chain.path().display());
        if let Some([start, length]) = servo.simulate_dropout_s {
            let id = servo.simulate_dropout_id.or(servos.last().map(|m| m.id)).unwrap_or(1);
            let shared = chain.shared();
            std::thread::spawn(move || {
                let silent = |on: bool| {
                    for m in shared.lock().unwrap().motors.iter_mut().filter(|m| m.id == id) {
                        m.silent = on;
                    }
                };
                std::thread::sleep(Duration::from_secs_f64(start));
                silent(true);
                std::thread::sleep(Duration::from_secs_f64(length));
                silent(false);
            });
        }
        Some(chain)
    } else {
        None
    };
    let port = chain.as_ref().map_or_else(|| PathBuf::from(&servo.port), |c| c.path().to_path_buf());
    let mut bus = ServoBus::open(&port, servo.baud, protocol)?;
    bus.reply_timeout = Duration::from_secs_f64(servo.reply_timeout_ms() / 1e3);
    let joints = servos
        .iter()
        .map(|m| ServoJoint { id: m.id, model: m.model.clone(), current_limit: m.current_limit })
        .collect();
    let arm = ServoArm::open(bus, joints, cal, follower).with_context(|| format!("{what}: opening the servos"))?;
    Ok(Opened { chain, arm })
}

/// A follower of `dynamixel` or `feetech` servos (and its simulated chain, to keep).
pub fn open_arm(setup: &Setup, spec: &ArmSpec) -> anyhow::Result<(Option<SimulatedChain>, ServoArm)> {
    let protocol = if spec.driver == ArmDriver::Dynamixel { Protocol::Dynamixel } else { Protocol::Feetech };
    let cal = can::calibration(setup, can::arm_id(spec), &spec.lower, &spec.upper)?;
    let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
    let initial = spec.initial.clone().unwrap_or_else(|| limits.middle());
    let servo = spec.servo.as_ref().expect("checked by the setup");
    let what = format!("arm `{}`", spec.name.get_ref());
    let o = open(&what, protocol, servo, &spec.servos, cal, &initial, true)?;
    Ok((o.chain, o.arm))
}

/// A servo arm or leader opened limp (torque off) with no calibration, for
/// `foresight calibrate`; a simulated leader's motors move in its waves, as
/// an operator's hands would. `None`: `name` is not a servo arm.
pub fn open_for_calibration(setup: &Setup, name: &str) -> anyhow::Result<Option<LimpServos>> {
    let (protocol, id, servo, servos, lower, upper, waves) = if let Some(a) = setup.arm(name) {
        if !matches!(a.driver, ArmDriver::Dynamixel | ArmDriver::Feetech) {
            return Ok(None);
        }
        let p = if a.driver == ArmDriver::Dynamixel { Protocol::Dynamixel } else { Protocol::Feetech };
        (p, can::arm_id(a).to_string(), a.servo.as_ref(), &a.servos, &a.lower, &a.upper, None)
    } else if let Some(l) = setup.leader.iter().find(|l| l.name.get_ref() == name) {
        if !matches!(l.driver, LeaderDriver::Dynamixel | LeaderDriver::Feetech) {
            return Ok(None);
        }
        let p = if l.driver == LeaderDriver::Dynamixel { Protocol::Dynamixel } else { Protocol::Feetech };
        let waves = (l.period_s, l.amplitude);
        (p, can::leader_id(l).to_string(), l.servo.as_ref(), &l.servos, &l.lower, &l.upper, Some(waves))
    } else {
        return Ok(None);
    };
    let limits = JointLimits::new(lower.clone(), upper.clone())?;
    let servo = servo.expect("checked by the setup");
    let raw = Calibration::identity(&id, &limits);
    let operator = waves.map(|(period, amplitude)| Waves::new(limits.clone(), period, amplitude));
    let initial = operator.as_ref().map_or_else(|| limits.middle(), |w| w.position(0.0));
    let Opened { chain, arm } = open(&format!("`{name}`"), protocol, servo, servos, raw, &initial, false)?;
    let describe = format!("`{name}` ({} {protocol:?} servos on {})", servos.len(), arm.bus().path());
    Ok(Some(LimpServos { id, describe, limits, arm, chain, operator, start: now_ns() }))
}

/// Servos with torque off, read for calibration.
pub struct LimpServos {
    /// The arm id its calibration is stored under.
    pub id: String,
    pub describe: String,
    pub limits: JointLimits,
    arm: ServoArm,
    chain: Option<SimulatedChain>,
    operator: Option<Waves>,
    start: u64,
}

impl LimpServos {
    /// The raw joint positions (identity calibration), or None on a bus fault.
    pub fn read(&mut self) -> Option<Vec<f32>> {
        let now = now_ns();
        if let (Some(chain), Some(w)) = (&self.chain, &self.operator) {
            let q = w.position((now - self.start) as f64 / 1e9);
            chain.with(|c| c.motors.iter_mut().zip(&q).for_each(|(m, &q)| m.position = ticks(q)));
        }
        std::thread::sleep(Duration::from_millis(5));
        let r = self.arm.read(now);
        self.arm.fault().is_none().then_some(r.position)
    }
}

/// A leader of servos with torque off: read every control period and
/// published. While the bus fails nothing is published, and the followers'
/// watchdogs hold them. A simulated leader's motors move in waves, as an
/// operator's hands would.
pub fn run_leader(bus: &Bus, setup: &Setup, spec: &LeaderSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let protocol = if spec.driver == LeaderDriver::Dynamixel { Protocol::Dynamixel } else { Protocol::Feetech };
    let cal = can::calibration(setup, can::leader_id(spec), &spec.lower, &spec.upper)?;
    let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
    let operator = Waves::new(limits.clone(), spec.period_s, spec.amplitude);
    let servo = spec.servo.as_ref().expect("checked by the setup");
    let what = format!("leader `{name}`");
    let Opened { chain, mut arm } = open(&what, protocol, servo, &spec.servos, cal, &operator.position(0.0), false)?;
    let mut out = bus.publisher::<ArmState>(&topic::arm_state(name))?;
    let mut ticker = Ticker::new(setup.control_hz);
    let start = now_ns();
    tracing::info!("leader `{name}` up: {} {protocol:?} servos on {}", spec.servos.len(), arm.bus().path());
    let mut failing = false;
    while !signals::stop_requested() {
        ticker.wait();
        let now = now_ns();
        if let Some(chain) = &chain {
            let q = operator.position((now - start) as f64 / 1e9);
            chain.with(|c| c.motors.iter_mut().zip(&q).for_each(|(m, &q)| m.position = ticks(q)));
        }
        let reading = arm.read(now);
        match arm.fault() {
            Some(e) => {
                if !failing {
                    tracing::warn!("leader `{name}`: {e}; its followers will hold");
                }
                failing = true;
            }
            None => {
                if failing {
                    tracing::info!("leader `{name}` reads again");
                }
                failing = false;
                let mut state = ArmState::new(&reading.position);
                state.header.timestamp_ns = now;
                out.publish(state)?;
            }
        }
    }
    tracing::info!("leader `{name}` bus: {}", serde_json::to_string(&arm.bus().counters())?);
    Ok(())
}
