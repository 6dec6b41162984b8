//! The leader node: publishes leader arm states. The drivers today are
//! scripted operators: `waves` (stand-in setups) and `scripted` (the ALOHA
//! sim's demonstrations).

use std::time::{Duration, Instant};

use anyhow::Context;
use foresight_drivers::can::PiperLeader;
use foresight_drivers::scripted::Waves;
use foresight_drivers::sim::{demonstrate, Demonstration, EndEffectorWorld};
use foresight_drivers::JointLimits;
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{ArmState, SimStatus};
use foresight_runtime::setup::{LeaderDriver, LeaderSpec, Setup};

use super::can;

use crate::signals;

pub fn run(bus: &Bus, setup: &Setup, spec: &LeaderSpec) -> anyhow::Result<()> {
    match spec.driver {
        LeaderDriver::Waves => run_waves(bus, setup, spec),
        LeaderDriver::Scripted => run_scripted(bus, setup, spec),
        LeaderDriver::Piper => run_piper(bus, setup, spec),
        LeaderDriver::Dynamixel | LeaderDriver::Feetech => super::servo::run_leader(bus, setup, spec),
    }
}

/// A Piper in teaching mode: one state per full set of joint frames, sent
/// as soon as the last frame of the set arrives. When it goes quiet nothing
/// is published, and the followers' watchdogs hold them.
fn run_piper(bus: &Bus, setup: &Setup, spec: &LeaderSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let _operator = can::simulate_leader(spec)?;
    let settings = can::settings(spec.can.as_ref().expect("checked by the setup"));
    let cal = can::calibration(setup, can::leader_id(spec), &spec.lower, &spec.upper)?;
    let mut leader = PiperLeader::connect(&settings, cal)?;
    let mut out = bus.publisher::<ArmState>(&topic::arm_state(name))?;
    let quiet_after = Duration::from_nanos((3e9 / setup.control_hz) as u64);
    tracing::info!("leader `{name}` up: Piper on {settings}");
    let mut quiet = false;
    while !signals::stop_requested() {
        match leader.next(quiet_after) {
            Ok(Some(r)) => {
                if quiet {
                    tracing::info!("leader `{name}` speaks again");
                    quiet = false;
                }
                let mut state = ArmState::new(&r.position);
                state.header.timestamp_ns = r.received_ns;
                out.publish(state)?;
            }
            Ok(None) if !quiet => {
                tracing::warn!("leader `{name}` silent for {} ms; its followers will hold", quiet_after.as_millis());
                quiet = true;
            }
            Ok(None) => {}
            Err(e) => {
                tracing::warn!("leader `{name}`: {e}");
                std::thread::sleep(quiet_after);
            }
        }
    }
    tracing::info!("leader `{name}` bus: {}", serde_json::to_string(&leader.bus().counters().snapshot())?);
    Ok(())
}

fn run_waves(bus: &Bus, setup: &Setup, spec: &LeaderSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
    let operator = Waves::new(limits, spec.period_s, spec.amplitude);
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

/// The scripted ALOHA operator. For each episode the sim announces, it plans
/// the task in the end-effector world (same seed, same objects) and then
/// plays the joint trajectory, one entry per step the sim has taken, as the
/// two leader arms' states: the followers get it through the normal teleop
/// path and the safety gates.
fn run_scripted(bus: &Bus, setup: &Setup, spec: &LeaderSpec) -> anyhow::Result<()> {
    let sim = setup.sim.as_ref().context("a scripted operator needs a [sim]")?;
    let mut world = EndEffectorWorld::new(sim.task)?;
    let arms = [spec.arms[0].get_ref(), spec.arms[1].get_ref()];
    let mut out = [
        bus.publisher::<ArmState>(&topic::arm_state(arms[0]))?,
        bus.publisher::<ArmState>(&topic::arm_state(arms[1]))?,
    ];
    let mut status = bus.subscriber::<SimStatus>(topic::SIM_STATUS)?;
    let wake = bus.wake_listener()?;
    let period_ns = (1e9 / setup.control_hz) as u64;
    tracing::info!(
        "scripted operator `{}` up: {} → {} and {}",
        spec.name.get_ref(),
        sim.task.as_str(),
        arms[0],
        arms[1]
    );

    let mut latest: Option<SimStatus> = None;
    let mut demo: Option<Demonstration> = None;
    let (mut episode, mut played, mut last_ns) = (u32::MAX, u32::MAX, 0u64);
    while !signals::stop_requested() {
        wake.wait(Duration::from_nanos(period_ns));
        if let Some(s) = status.latest()? {
            latest = Some(s);
        }
        let Some(st) = latest else { continue };
        if st.episode == u32::MAX {
            continue;
        }
        if st.episode != episode {
            let t0 = Instant::now();
            let d = demonstrate(&mut world, st.seed)?;
            tracing::info!(
                "episode {} (seed {}): planned {} steps in {:.2} s (planning reward {})",
                st.episode,
                st.seed,
                d.joints.len(),
                t0.elapsed().as_secs_f64(),
                d.planning_reward
            );
            (demo, episode, played) = (Some(d), st.episode, u32::MAX);
        }
        let Some(d) = &demo else { continue };
        let now = now_ns();
        // One trajectory entry per sim step; repeated after a period of
        // silence so the followers' watchdogs stay fed.
        if st.step == played && now < last_ns + period_ns {
            continue;
        }
        let q = d.joints[(st.step as usize).min(d.joints.len() - 1)];
        for (i, publisher) in out.iter_mut().enumerate() {
            let mut s = ArmState::new(&q[7 * i..7 * i + 7]);
            s.header.timestamp_ns = now;
            publisher.publish(s)?;
        }
        (played, last_ns) = (st.step, now);
    }
    Ok(())
}
