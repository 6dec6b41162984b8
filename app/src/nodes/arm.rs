//! The follower arm node: commands and mode changes in, through the safety
//! gate, to the arm; measured state out, every control period.
//!
//! The loop wakes on every bus event, so a command reaches the arm as soon
//! as it arrives, and at least once per control period, so the watchdog and
//! the state stream keep their rate when commands stop.

use std::time::Duration;

use foresight_drivers::can::{DamiaoArm, PiperArm, PiperControl};
use foresight_drivers::{Arm, JointLimits, SafetyGate, StandinArm};
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{arm_flags, ArmCommand, ArmState, ControlMode};
use foresight_runtime::setup::{ArmDriver, ArmSpec, OnFault, Setup};

use super::{can, servo};
use crate::signals;

fn open_arm(setup: &Setup, spec: &ArmSpec) -> anyhow::Result<Box<dyn Arm>> {
    let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
    Ok(match spec.driver {
        ArmDriver::Standin => {
            let initial = spec.initial.clone().unwrap_or_else(|| limits.middle());
            Box::new(StandinArm::new(limits, initial, spec.time_constant_s))
        }
        ArmDriver::Piper => {
            let bus = can::settings(spec.can.as_ref().expect("checked by the setup"));
            let cal = can::calibration(setup, can::arm_id(spec), &spec.lower, &spec.upper)?;
            let mut arm = PiperArm::connect(&bus, cal)?;
            if let Some((kp, kd)) = spec.mit.as_ref().and_then(|m| m.gains()) {
                arm.set_control(PiperControl::Mit { kp, kd });
            }
            arm.wait_for_feedback(Duration::from_secs(2))?;
            Box::new(arm)
        }
        ArmDriver::Damiao => {
            let bus = can::settings(spec.can.as_ref().expect("checked by the setup"));
            let cal = can::calibration(setup, can::arm_id(spec), &spec.lower, &spec.upper)?;
            Box::new(DamiaoArm::connect(&bus, can::damiao_joints(spec)?, cal)?)
        }
        ArmDriver::Dynamixel | ArmDriver::Feetech => unreachable!("opened by servo::open_arm"),
    })
}

pub fn run(bus: &Bus, setup: &Setup, spec: &ArmSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    // Simulated devices first: the driver expects an answer on connect.
    let _devices = can::simulate_arm(spec)?;
    let (_chain, mut arm) = match spec.driver {
        ArmDriver::Dynamixel | ArmDriver::Feetech => {
            let (chain, arm) = servo::open_arm(setup, spec)?;
            (chain, Box::new(arm) as Box<dyn Arm>)
        }
        _ => (None, open_arm(setup, spec)?),
    };
    let mut ticker = Ticker::new(setup.control_hz);
    let watchdog_ns = spec.watchdog_periods as u64 * ticker.period_ns();
    let mut gate = SafetyGate::new(arm.limits().clone(), spec.max_step, watchdog_ns);

    let mut state_out = bus.publisher::<ArmState>(&topic::arm_state(name))?;
    let mut commands = bus.subscriber::<ArmCommand>(&topic::arm_command(name))?;
    let mut modes = bus.subscriber::<ControlMode>(topic::CONTROL_MODE)?;
    let wake = bus.wake_listener()?;
    tracing::info!("arm `{name}` up at {} Hz ({} joints, {:?})", setup.control_hz, arm.limits().len(), spec.driver);

    let (mut last_hold, mut last_fault, mut last_sent_ns) = (None, None, 0);
    let mut on_fault = FaultResponse { policy: spec.on_fault, limp: false, retrying: false };
    let mut reading = arm.read(now_ns());
    while !signals::stop_requested() {
        let due = ticker.next_ns();
        let now = now_ns();
        if now < due {
            wake.wait(Duration::from_nanos(due - now));
        }
        let mut urgent = false;
        while let Some(m) = modes.try_recv()? {
            gate.on_mode(m.mode);
            urgent = true;
        }
        while let Some(c) = commands.try_recv()? {
            gate.on_command(&c, now_ns());
            urgent = true;
        }
        let tick = now_ns() >= ticker.next_ns();
        if !tick && !urgent {
            continue;
        }
        if tick {
            ticker.wait();
        }
        let now = now_ns();
        reading = arm.read(now);
        let fault = arm.fault();
        if on_fault.update(name, arm.as_mut(), fault.as_deref(), fault != last_fault) {
            // It moved while limp: hold and ramp from where it is now.
            gate.rebase();
        }
        last_fault = fault.clone();
        gate.set_fault(fault.is_some());
        let out = gate.step(now, &reading.position);
        let changed = out.hold != last_hold;
        if changed {
            match out.hold {
                Some(reason) => tracing::info!("arm `{name}` holds ({reason:?})"),
                None => tracing::info!("arm `{name}` follows commands"),
            }
            last_hold = out.hold;
        }
        // Commands go out as they arrive; a tick without one re-sends the
        // target only if nothing went out for a period (CAN bandwidth).
        if urgent || changed || now >= last_sent_ns + ticker.period_ns() {
            arm.command(&out.target);
            last_sent_ns = now;
        }
        // A state on every tick, and at once when a hold begins or ends (the
        // e-stop acknowledgement must not wait for the next tick).
        if tick || changed {
            let mut state = ArmState::new(&reading.position);
            state.velocity[..reading.velocity.len()].copy_from_slice(&reading.velocity);
            state.effort[..reading.effort.len()].copy_from_slice(&reading.effort);
            state.flags = out.flags | if on_fault.limp { 0 } else { arm_flags::ENABLED };
            state.header.timestamp_ns = now;
            state_out.publish(state)?;
        }
    }
    // Leave the arm where it is, and say so.
    arm.command(&reading.position);
    let mut last = ArmState::new(&reading.position);
    last.flags = arm_flags::HOLD;
    state_out.publish(last)?;
    if let Some(c) = arm.bus_counters() {
        tracing::info!("arm `{name}` bus: {}", serde_json::to_string(&c)?);
    }
    tracing::info!("arm `{name}` stopped, holding");
    Ok(())
}

/// What a device fault does beyond the gate's hold: with `on_fault =
/// "torque-off"`, torque off when it begins, back on where the arm then is
/// once it clears (tried again every tick until the motors take it).
struct FaultResponse {
    policy: OnFault,
    limp: bool,
    /// Torque did not come back on the first time (said once).
    retrying: bool,
}

impl FaultResponse {
    /// The arm's fault as of this reading (`changed` since the last);
    /// true when torque has just come back on.
    fn update(&mut self, name: &str, arm: &mut dyn Arm, fault: Option<&str>, changed: bool) -> bool {
        match fault {
            Some(f) if changed => match (self.policy, self.limp) {
                (OnFault::TorqueOff, false) => {
                    self.limp = true;
                    match arm.torque_off() {
                        Ok(()) => tracing::warn!("arm `{name}` fault: {f}; torque off (on_fault = \"torque-off\")"),
                        Err(e) => tracing::warn!("arm `{name}` fault: {f}; torque off, but not on every motor: {e}"),
                    }
                }
                (_, true) => tracing::warn!("arm `{name}` fault: {f}; torque stays off"),
                (OnFault::Hold, false) => tracing::warn!("arm `{name}` fault: {f}; holding"),
            },
            Some(_) => {}
            None if self.limp => match arm.torque_on_here() {
                Ok(()) => {
                    self.limp = false;
                    self.retrying = false;
                    tracing::info!("arm `{name}` fault cleared; torque on where the arm is now");
                    return true;
                }
                Err(e) if !self.retrying => {
                    self.retrying = true;
                    tracing::warn!("arm `{name}` fault cleared, but torque is not back on yet ({e}); trying each tick");
                }
                Err(_) => {}
            },
            None if changed => tracing::info!("arm `{name}` fault cleared"),
            None => {}
        }
        false
    }
}
