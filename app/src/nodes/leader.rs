//! The leader node: publishes the leader arm's joint state every control
//! period. Today's driver is a scripted operator (`waves`).

use foresight_core::bus::{topic, Bus};
use foresight_core::clock::{now_ns, Ticker};
use foresight_core::msg::ArmState;
use foresight_core::setup::{LeaderDriver, LeaderSpec, Setup};
use foresight_drivers::scripted::Waves;
use foresight_drivers::JointLimits;

use crate::signals;

pub fn run(bus: &Bus, setup: &Setup, spec: &LeaderSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let limits =
        JointLimits::new(spec.lower.clone(), spec.upper.clone()).map_err(anyhow::Error::msg)?;
    let operator = match spec.driver {
        LeaderDriver::Waves => Waves::new(limits, spec.period_s, spec.amplitude),
    };
    let mut out = bus.publisher::<ArmState>(&topic::arm_state(name))?;
    let mut ticker = Ticker::new(setup.control_hz);
    let start = now_ns();
    tracing::info!("leader `{name}` up ({:?})", spec.driver);
    while !signals::stop_requested() {
        ticker.wait();
        let now = now_ns();
        let mut state = ArmState::new(&operator.position((now - start) as f64 / 1e9));
        state.header.timestamp_ns = now;
        out.publish(state)?;
    }
    Ok(())
}
