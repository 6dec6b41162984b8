//! The sim node: the simulated ALOHA world. Both follower arms go through
//! their safety gates into the physics; their states, the camera and the
//! task's reward come out after every 20 ms control step.
//!
//! `realtime = true` steps on the wall clock. Otherwise a step is taken as
//! soon as a fresh command has arrived for every arm the mode's commander
//! drives (so a scripted leader and the sim run in lockstep, as fast as the
//! CPU allows), or, without any, an idle step every
//! `watchdog_periods` control periods. In lockstep the safety gates run on
//! the simulation's clock, so a slow render never looks like a silent leader
//! while a leader that really stops still trips the watchdog.
//!
//! In policy mode a lockstep sim takes no idle steps: simulated time waits
//! for the policy's next command, so inference time never shows in the
//! task's outcome. The sim starts in the mode the console announces first,
//! so no idle step is taken while that announcement is on its way. After a
//! reset the new episode's first observation is published at once; after an
//! episode's last step the sim takes no more until the next episode begins,
//! and commands meant for the old one are dropped.

use foresight_drivers::sim::{JointWorld, EPISODE_STEPS, JOINTS, MAX_REWARD};
use foresight_drivers::{JointLimits, SafetyGate};
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{
    arm_flags, ArmCommand, ArmState, ControlMode, Episode, FrameHeader, Mode, PixelFormat, SimStatus,
};
use foresight_runtime::robots::vx300s;
use foresight_runtime::setup::{Setup, SimSpec};
use std::time::Duration;

use crate::signals;

pub fn run(bus: &Bus, setup: &Setup, spec: &SimSpec) -> anyhow::Result<()> {
    let mut world = JointWorld::new(spec.task)?;
    world.reset(spec.seed)?;
    let limits = JointLimits::new(vx300s::LOWER.to_vec(), vx300s::UPPER.to_vec())?;
    let mut ticker = Ticker::new(setup.control_hz);
    let period_ns = ticker.period_ns();
    let watchdog_ns = spec.watchdog_periods as u64 * period_ns;
    let mut gates = [
        SafetyGate::new(limits.clone(), spec.max_step, watchdog_ns),
        SafetyGate::new(limits, spec.max_step, watchdog_ns),
    ];

    let arms = [spec.arms[0].get_ref().as_str(), spec.arms[1].get_ref().as_str()];
    let mut states = [
        bus.publisher::<ArmState>(&topic::arm_state(arms[0]))?,
        bus.publisher::<ArmState>(&topic::arm_state(arms[1]))?,
    ];
    let mut commands = [
        bus.subscriber::<ArmCommand>(&topic::arm_command(arms[0]))?,
        bus.subscriber::<ArmCommand>(&topic::arm_command(arms[1]))?,
    ];
    let mut modes = bus.subscriber::<ControlMode>(topic::CONTROL_MODE)?;
    let mut episodes = bus.subscriber::<Episode>(topic::SIM_EPISODE)?;
    let mut status_out = bus.publisher::<SimStatus>(topic::SIM_STATUS)?;
    let mut frames = match &spec.camera {
        Some(c) => Some((
            c,
            bus.slice_publisher::<FrameHeader>(
                &topic::camera_frame(c.name.get_ref()),
                (c.width * c.height * 3) as usize,
            )?,
        )),
        None => None,
    };
    let wake = bus.wake_listener()?;
    tracing::info!(
        "sim `{}` up: {} ({}), arms {} and {}",
        spec.name.get_ref(),
        spec.task.as_str(),
        if spec.realtime { "real time" } else { "as fast as commands arrive" },
        arms[0],
        arms[1]
    );

    let mut status = SimStatus {
        header: Default::default(),
        episode: u32::MAX,
        seed: spec.seed,
        step: 0,
        reward: 0,
        max_reward: 0,
        success: 0,
        realtime_factor: 0.0,
    };
    let (mut started, mut episode_start_ns, mut physics_steps, mut last_step_ns) = (false, now_ns(), 0u64, 0u64);
    // The simulation's own clock: one control period per step.
    let mut sim_ns = 0u64;
    // The mode the console announces first, known before the announcement arrives.
    let mut mode = setup.initial_mode();
    gates.iter_mut().for_each(|g| g.on_mode(mode));
    // Arms the mode's commander drives, arms seen commanded in this mode,
    // and those with a command not yet stepped on.
    let mut awaited = awaited_arms(setup, arms, mode);
    let (mut commanded, mut waiting) = ([false; 2], [false; 2]);
    // A reset's first observation is still to be published.
    let mut show_reset = false;
    while !signals::stop_requested() {
        if spec.realtime {
            ticker.wait();
        } else {
            wake.wait(Duration::from_nanos(period_ns));
        }
        let now = now_ns();
        let clock = if spec.realtime { now } else { sim_ns };
        if let Some(e) = episodes.latest()? {
            if e.index != status.episode {
                world.reset(e.seed)?;
                // The reset moved the arms: targets from the last episode must not pull them back.
                gates.iter_mut().for_each(SafetyGate::rebase);
                tracing::info!("episode {} (seed {})", e.index, e.seed);
                status = SimStatus {
                    episode: e.index,
                    seed: e.seed,
                    step: 0,
                    reward: 0,
                    max_reward: 0,
                    success: 0,
                    ..status
                };
                (started, episode_start_ns, physics_steps) = (false, now, 0);
                // Commands sent for the last episode must not move this one.
                drain(&mut commands)?;
                waiting = [false; 2];
                show_reset = true;
            }
        }
        while let Some(m) = modes.try_recv()? {
            gates.iter_mut().for_each(|g| g.on_mode(m.mode));
            if m.mode != mode {
                (awaited, commanded) = (awaited_arms(setup, arms, m.mode), [false; 2]);
            }
            mode = m.mode;
        }
        let over = !spec.realtime && status.episode != u32::MAX && status.step as usize > EPISODE_STEPS;
        if over {
            drain(&mut commands)?;
            waiting = [false; 2];
            continue;
        }
        for (i, (gate, sub)) in gates.iter_mut().zip(commands.iter_mut()).enumerate() {
            while let Some(c) = sub.try_recv()? {
                gate.on_command(&c, clock);
                (commanded[i], waiting[i]) = (true, true);
            }
        }
        // One step per command to every arm that is commanded at all: the two
        // arms' commands are published one after the other, and a step between
        // them would take one arm's new target with the other's old one.
        let fresh = waiting.iter().any(|w| *w) && (0..2).all(|i| waiting[i] || !(awaited[i] || commanded[i]));
        if fresh || spec.realtime {
            waiting = [false; 2];
        }
        // Lockstep without fresh commands: show a reset, take an idle step
        // once the watchdog period has passed, or (policy mode) wait.
        let idle = !spec.realtime && !fresh;
        let step = !idle || (!show_reset && mode != Mode::Policy && now >= last_step_ns + watchdog_ns);
        if idle && !step && !show_reset {
            continue;
        }
        show_reset = false;

        let mut flags = [arm_flags::ENABLED; 2];
        if step {
            last_step_ns = now;
            let measured = world.qpos()?;
            let mut target = [0.0f32; JOINTS];
            for (i, gate) in gates.iter_mut().enumerate() {
                let out = gate.step(clock, &measured[7 * i..7 * i + 7]);
                target[7 * i..7 * i + 7].copy_from_slice(&out.target);
                flags[i] |= out.flags;
            }
            let reward = world.step(&target)? as u32;
            physics_steps += 1;
            sim_ns += period_ns;
            // Lockstep counts commanded steps only; real time counts them all
            // once the leader has started.
            started |= fresh;
            if (spec.realtime && started) || fresh {
                status.step += 1;
            }
            status.reward = reward;
            status.max_reward = status.max_reward.max(reward);
            status.success = (status.max_reward >= MAX_REWARD as u32) as u32;
            let wall = (now_ns() - episode_start_ns) as f64;
            status.realtime_factor = (physics_steps as f64 * period_ns as f64 / wall.max(1.0)) as f32;
        }

        let (q, dq) = (world.qpos()?, world.qvel()?);
        let stamp = now_ns();
        for i in 0..2 {
            let mut s = ArmState::new(&q[7 * i..7 * i + 7]);
            s.velocity[..7].copy_from_slice(&dq[7 * i..7 * i + 7]);
            s.flags = flags[i];
            s.header.timestamp_ns = stamp;
            states[i].publish(s)?;
        }
        if let Some((cam, out)) = frames.as_mut() {
            if !step || physics_steps % cam.every as u64 == 0 {
                let mut header = FrameHeader::new(cam.width, cam.height, PixelFormat::Rgb8);
                header.header.timestamp_ns = stamp;
                let mut result = Ok(());
                out.publish_with(header, header.payload_len(), |buf| {
                    result = world.render_into(cam.name.get_ref(), cam.width, cam.height, cam.shadows, buf);
                })?;
                result?;
            }
        }
        // The step's stamp, as on its states and frame: the recorder pairs them on it.
        status.header.timestamp_ns = stamp;
        status_out.publish(status)?;
    }
    tracing::info!("sim `{}` stopped", spec.name.get_ref());
    Ok(())
}

/// The arms a lockstep step waits for in `mode`: all the policy's followers,
/// or those with a teleop leader. Waiting only for arms already seen
/// commanded would let a run's first step fall between its first two
/// commands, with one arm's target and the other arm held, depending on
/// when the sim woke.
fn awaited_arms(setup: &Setup, arms: [&str; 2], mode: Mode) -> [bool; 2] {
    let followers = setup.followers();
    arms.map(|arm| match mode {
        Mode::Policy => setup.policy.is_some() && followers.iter().any(|f| f.name == arm),
        Mode::Teleop => setup.teleop.iter().any(|p| p.follower.get_ref() == arm),
        _ => false,
    })
}

/// Drops every queued command.
fn drain(commands: &mut [foresight_runtime::bus::Subscriber<ArmCommand>]) -> anyhow::Result<()> {
    for sub in commands {
        while sub.try_recv()?.is_some() {}
    }
    Ok(())
}
