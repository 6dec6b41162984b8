//! The follower arm node: commands and mode changes in, through the safety
//! gate, to the arm; measured state out, every control period.

use foresight_core::bus::{topic, Bus};
use foresight_core::clock::{now_ns, Ticker};
use foresight_core::msg::{arm_flags, ArmCommand, ArmState, ControlMode};
use foresight_core::setup::{ArmDriver, ArmSpec, Setup};
use foresight_drivers::{Arm, JointLimits, SafetyGate, StandinArm};

use crate::signals;

pub fn run(bus: &Bus, setup: &Setup, spec: &ArmSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone()).map_err(anyhow::Error::msg)?;
    let mut arm: Box<dyn Arm> = match spec.driver {
        ArmDriver::Standin => {
            let initial = spec.initial.clone().unwrap_or_else(|| limits.middle());
            Box::new(StandinArm::new(limits.clone(), initial, spec.time_constant_s))
        }
    };
    let mut ticker = Ticker::new(setup.control_hz);
    let watchdog_ns = spec.watchdog_periods as u64 * ticker.period_ns();
    let mut gate = SafetyGate::new(limits, spec.max_step, watchdog_ns);

    let mut state_out = bus.publisher::<ArmState>(&topic::arm_state(name))?;
    let mut commands = bus.subscriber::<ArmCommand>(&topic::arm_command(name))?;
    let mut modes = bus.subscriber::<ControlMode>(topic::CONTROL_MODE)?;
    tracing::info!("arm `{name}` up at {} Hz ({} joints)", setup.control_hz, arm.limits().len());

    let mut last_hold = None;
    while !signals::stop_requested() {
        ticker.wait();
        while let Some(m) = modes.try_recv()? {
            gate.on_mode(m.mode);
        }
        while let Some(c) = commands.try_recv()? {
            gate.on_command(&c, now_ns());
        }
        let now = now_ns();
        let reading = arm.read(now);
        let out = gate.step(now, &reading.position);
        if out.hold != last_hold {
            match out.hold {
                Some(reason) => tracing::info!("arm `{name}` holds ({reason:?})"),
                None => tracing::info!("arm `{name}` follows commands"),
            }
            last_hold = out.hold;
        }
        arm.command(&out.target);
        let mut state = ArmState::new(&reading.position);
        state.velocity[..reading.velocity.len()].copy_from_slice(&reading.velocity);
        state.effort[..reading.effort.len()].copy_from_slice(&reading.effort);
        state.flags = out.flags | arm_flags::ENABLED;
        state.header.timestamp_ns = now;
        state_out.publish(state)?;
    }
    // Leave the arm where it is, and say so.
    let reading = arm.read(now_ns());
    arm.command(&reading.position);
    let mut last = ArmState::new(&reading.position);
    last.flags = arm_flags::HOLD;
    state_out.publish(last)?;
    tracing::info!("arm `{name}` stopped, holding");
    Ok(())
}
