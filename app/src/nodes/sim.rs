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
use foresight_runtime::bus::{topic, Bus, Publisher, SlicePublisher, Subscriber, WakeListener};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{
    arm_flags, ArmCommand, ArmState, ControlMode, Episode, FrameHeader, Mode, PixelFormat, SimStatus,
};
use foresight_runtime::robots::vx300s;
use foresight_runtime::setup::{Setup, SimCameraSpec, SimSpec};
use std::time::Duration;

use crate::signals;

pub fn run(bus: &Bus, setup: &Setup, spec: &SimSpec) -> anyhow::Result<()> {
    let mut node = SimNode::open(bus, setup, spec)?;
    while !signals::stop_requested() {
        node.tick()?;
    }
    tracing::info!("sim `{}` stopped", spec.name.get_ref());
    Ok(())
}

/// The world, its arms' gates and ports, and where the episode is.
struct SimNode<'a> {
    setup: &'a Setup,
    spec: &'a SimSpec,
    world: JointWorld,
    gates: [SafetyGate; 2],
    arms: [&'a str; 2],
    states: [Publisher<ArmState>; 2],
    commands: [Subscriber<ArmCommand>; 2],
    modes: Subscriber<ControlMode>,
    episodes: Subscriber<Episode>,
    status_out: Publisher<SimStatus>,
    frames: Option<(&'a SimCameraSpec, SlicePublisher<FrameHeader>)>,
    ticker: Ticker,
    wake: WakeListener,
    period_ns: u64,
    watchdog_ns: u64,
    status: SimStatus,
    /// Real time: the leader has sent its first command this episode.
    started: bool,
    episode_start_ns: u64,
    physics_steps: u64,
    last_step_ns: u64,
    /// The simulation's own clock: one control period per step.
    sim_ns: u64,
    mode: Mode,
    /// Arms the mode's commander drives, arms seen commanded in this mode,
    /// and those with a command not yet stepped on.
    awaited: [bool; 2],
    commanded: [bool; 2],
    waiting: [bool; 2],
    /// A reset's first observation is still to be published.
    show_reset: bool,
}

impl<'a> SimNode<'a> {
    fn open(bus: &Bus, setup: &'a Setup, spec: &'a SimSpec) -> anyhow::Result<Self> {
        let mut world = JointWorld::new(spec.task)?;
        world.reset(spec.seed)?;
        let limits = JointLimits::new(vx300s::LOWER.to_vec(), vx300s::UPPER.to_vec())?;
        let ticker = Ticker::new(setup.control_hz);
        let period_ns = ticker.period_ns();
        let watchdog_ns = spec.watchdog_periods as u64 * period_ns;
        let mut gates = [
            SafetyGate::new(limits.clone(), spec.max_step, watchdog_ns),
            SafetyGate::new(limits, spec.max_step, watchdog_ns),
        ];
        let arms = [spec.arms[0].get_ref().as_str(), spec.arms[1].get_ref().as_str()];
        let states = [bus.publisher(&topic::arm_state(arms[0]))?, bus.publisher(&topic::arm_state(arms[1]))?];
        let commands = [bus.subscriber(&topic::arm_command(arms[0]))?, bus.subscriber(&topic::arm_command(arms[1]))?];
        let frames = match &spec.camera {
            Some(c) => Some((
                c,
                bus.slice_publisher(&topic::camera_frame(c.name.get_ref()), (c.width * c.height * 3) as usize)?,
            )),
            None => None,
        };
        tracing::info!(
            "sim `{}` up: {} ({}), arms {} and {}",
            spec.name.get_ref(),
            spec.task.as_str(),
            if spec.realtime { "real time" } else { "as fast as commands arrive" },
            arms[0],
            arms[1]
        );
        // The mode the console announces first, known before the announcement arrives.
        let mode = setup.initial_mode();
        gates.iter_mut().for_each(|g| g.on_mode(mode));
        Ok(Self {
            setup,
            spec,
            world,
            gates,
            arms,
            states,
            commands,
            modes: bus.subscriber(topic::CONTROL_MODE)?,
            episodes: bus.subscriber(topic::SIM_EPISODE)?,
            status_out: bus.publisher(topic::SIM_STATUS)?,
            frames,
            ticker,
            wake: bus.wake_listener()?,
            period_ns,
            watchdog_ns,
            status: SimStatus {
                header: Default::default(),
                episode: u32::MAX,
                seed: spec.seed,
                step: 0,
                reward: 0,
                max_reward: 0,
                success: 0,
                realtime_factor: 0.0,
            },
            started: false,
            episode_start_ns: now_ns(),
            physics_steps: 0,
            last_step_ns: 0,
            sim_ns: 0,
            mode,
            awaited: awaited_arms(setup, arms, mode),
            commanded: [false; 2],
            waiting: [false; 2],
            show_reset: false,
        })
    }

    fn tick(&mut self) -> anyhow::Result<()> {
        let realtime = self.spec.realtime;
        if realtime {
            self.ticker.wait();
        } else {
            self.wake.wait(Duration::from_nanos(self.period_ns));
        }
        let now = now_ns();
        let clock = if realtime { now } else { self.sim_ns };
        if let Some(e) = self.episodes.latest()? {
            if e.index != self.status.episode {
                self.begin_episode(e, now)?;
            }
        }
        while let Some(m) = self.modes.try_recv()? {
            self.gates.iter_mut().for_each(|g| g.on_mode(m.mode));
            if m.mode != self.mode {
                (self.awaited, self.commanded) = (awaited_arms(self.setup, self.arms, m.mode), [false; 2]);
            }
            self.mode = m.mode;
        }
        let over = !realtime && self.status.episode != u32::MAX && self.status.step as usize > EPISODE_STEPS;
        if over {
            drain(&mut self.commands)?;
            self.waiting = [false; 2];
            return Ok(());
        }
        let fresh = self.take_commands(clock)?;
        // Lockstep without fresh commands: show a reset, take an idle step
        // once the watchdog period has passed, or (policy mode) wait.
        let idle = !realtime && !fresh;
        let step =
            !idle || (!self.show_reset && self.mode != Mode::Policy && now >= self.last_step_ns + self.watchdog_ns);
        if idle && !step && !self.show_reset {
            return Ok(());
        }
        self.show_reset = false;
        let flags = match step {
            true => self.physics_step(now, clock, fresh)?,
            false => [arm_flags::ENABLED; 2],
        };
        self.publish(step, flags)
    }

    fn begin_episode(&mut self, e: Episode, now: u64) -> anyhow::Result<()> {
        self.world.reset(e.seed)?;
        // The reset moved the arms: targets from the last episode must not pull them back.
        self.gates.iter_mut().for_each(SafetyGate::rebase);
        tracing::info!("episode {} (seed {})", e.index, e.seed);
        self.status =
            SimStatus { episode: e.index, seed: e.seed, step: 0, reward: 0, max_reward: 0, success: 0, ..self.status };
        (self.started, self.episode_start_ns, self.physics_steps) = (false, now, 0);
        // Commands sent for the last episode must not move this one.
        drain(&mut self.commands)?;
        self.waiting = [false; 2];
        self.show_reset = true;
        Ok(())
    }

    /// Queued commands into the gates; whether a step is due on them.
    fn take_commands(&mut self, clock: u64) -> anyhow::Result<bool> {
        for (i, (gate, sub)) in self.gates.iter_mut().zip(self.commands.iter_mut()).enumerate() {
            while let Some(c) = sub.try_recv()? {
                gate.on_command(&c, clock);
                (self.commanded[i], self.waiting[i]) = (true, true);
            }
        }
        // One step per command to every arm that is commanded at all: the two
        // arms' commands are published one after the other, and a step between
        // them would take one arm's new target with the other's old one.
        let (waiting, awaited, commanded) = (self.waiting, self.awaited, self.commanded);
        let fresh = waiting.iter().any(|w| *w) && (0..2).all(|i| waiting[i] || !(awaited[i] || commanded[i]));
        if fresh || self.spec.realtime {
            self.waiting = [false; 2];
        }
        Ok(fresh)
    }

    /// The gates' targets into the physics; each arm's flags.
    fn physics_step(&mut self, now: u64, clock: u64, fresh: bool) -> anyhow::Result<[u32; 2]> {
        let mut flags = [arm_flags::ENABLED; 2];
        self.last_step_ns = now;
        let measured = self.world.qpos()?;
        let mut target = [0.0f32; JOINTS];
        for (i, gate) in self.gates.iter_mut().enumerate() {
            let out = gate.step(clock, &measured[7 * i..7 * i + 7]);
            target[7 * i..7 * i + 7].copy_from_slice(&out.target);
            flags[i] |= out.flags;
        }
        let reward = self.world.step(&target)? as u32;
        self.physics_steps += 1;
        self.sim_ns += self.period_ns;
        // Lockstep counts commanded steps only; real time counts them all
        // once the leader has started.
        self.started |= fresh;
        let status = &mut self.status;
        if (self.spec.realtime && self.started) || fresh {
            status.step += 1;
        }
        status.reward = reward;
        status.max_reward = status.max_reward.max(reward);
        status.success = (status.max_reward >= MAX_REWARD as u32) as u32;
        let wall = (now_ns() - self.episode_start_ns) as f64;
        status.realtime_factor = (self.physics_steps as f64 * self.period_ns as f64 / wall.max(1.0)) as f32;
        Ok(flags)
    }

    /// The arms' states, the camera's frame (every `every` steps) and the status, with one stamp.
    fn publish(&mut self, stepped: bool, flags: [u32; 2]) -> anyhow::Result<()> {
        let (q, dq) = (self.world.qpos()?, self.world.qvel()?);
        let stamp = now_ns();
        for i in 0..2 {
            let mut s = ArmState::new(&q[7 * i..7 * i + 7]);
            s.velocity[..7].copy_from_slice(&dq[7 * i..7 * i + 7]);
            s.flags = flags[i];
            s.header.timestamp_ns = stamp;
            self.states[i].publish(s)?;
        }
        if let Some((cam, out)) = self.frames.as_mut() {
            if !stepped || self.physics_steps.is_multiple_of(cam.every as u64) {
                let mut header = FrameHeader::new(cam.width, cam.height, PixelFormat::Rgb8);
                header.header.timestamp_ns = stamp;
                let world = &mut self.world;
                let mut result = Ok(());
                out.publish_with(header, header.payload_len(), |buf| {
                    result = world.render_into(cam.name.get_ref(), cam.width, cam.height, cam.shadows, buf);
                })?;
                result?;
            }
        }
        // The step's stamp, as on its states and frame: the recorder pairs them on it.
        self.status.header.timestamp_ns = stamp;
        self.status_out.publish(self.status)?;
        Ok(())
    }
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
fn drain(commands: &mut [Subscriber<ArmCommand>]) -> anyhow::Result<()> {
    for sub in commands {
        while sub.try_recv()?.is_some() {}
    }
    Ok(())
}
