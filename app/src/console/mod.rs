//! The headless console: the operator's seat without a screen. It maps
//! leader states to follower commands (teleop), holds the followers while a
//! node is down, watches every stream, checks the setup's limits and writes
//! the rerun recording. The window (when there is one) takes the same seat.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use foresight_drivers::JointLimits;
use foresight_runtime::bus::{topic, Bus, Publisher, SliceSubscriber, Subscriber, WakeListener};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{ArmCommand, ArmState, ControlMode, FrameHeader, Mode, PixelFormat};
use foresight_runtime::setup::{GripperMap, Setup};

use crate::episodes::{Episodes, TaskReport};
use crate::operator::{Control, OperatorInputs};
use crate::report::{Event, PolicyReport, RecordingReport, StreamReport, TrackingReport};
use crate::rrd::RrdLog;
use crate::shared::{Shared, SupervisorEvent};
use foresight_core::policy::imagination::ImaginationReport;
use policy::PolicyWatch;

mod followers;
mod links;
mod policy;
pub mod recording;

/// The recorder node's name.
const RECORDER: &str = "recorder";
mod camera_sync;
pub use camera_sync::CameraSyncReport;
mod summary;

pub struct ConsoleOptions {
    pub start_ns: u64,
    pub rrd: Option<PathBuf>,
    /// Simulated episodes to play (None: until the run ends).
    pub episodes: Option<u32>,
    pub control: Control,
    /// The window's commands, when there is a window.
    pub window: Option<std::sync::mpsc::Receiver<crate::operator::Command>>,
}

/// What the console saw, for the report.
pub struct ConsoleSummary {
    pub task: Option<TaskReport>,
    pub policy: Option<PolicyReport>,
    pub streams: BTreeMap<String, StreamReport>,
    pub teleop: BTreeMap<String, TrackingReport>,
    pub recording: Option<RecordingReport>,
    pub imagination: Option<ImaginationReport>,
    pub camera_sync: Option<CameraSyncReport>,
    pub bridges: BTreeMap<String, crate::report::BridgeReport>,
    pub events: Vec<Event>,
    pub failures: Vec<String>,
}

struct Follower {
    name: String,
    /// Not checked against its limits when measured (see `setup::Follower`).
    gripper: Option<usize>,
    /// The node that publishes its state.
    node: String,
    limits: JointLimits,
    states: Subscriber<ArmState>,
    commands: Publisher<ArmCommand>,
    latest: Option<ArmState>,
    hold_reported: bool,
    fault_reported: bool,
    estop_acknowledged: bool,
}

struct Leader {
    name: String,
    node: String,
    states: Subscriber<ArmState>,
    latest: Option<ArmState>,
}

struct Camera {
    name: String,
    node: String,
    frames: SliceSubscriber<FrameHeader>,
}

struct Pair {
    leader: usize,
    follower: usize,
    gripper: Option<GripperMap>,
    tracking: TrackingReport,
    error_sum: f64,
}

/// Down intervals of a node: (went down, came back or u64::MAX).
type Downtime = BTreeMap<String, Vec<(u64, u64)>>;

struct Console {
    wake: WakeListener,
    setup: Setup,
    opts: ConsoleOptions,
    shared: Arc<Shared>,
    followers: Vec<Follower>,
    leaders: Vec<Leader>,
    cameras: Vec<Camera>,
    camera_sync: Option<camera_sync::CameraSync>,
    pairs: Vec<Pair>,
    mode_out: Publisher<ControlMode>,
    mode: Mode,
    /// Nodes that died and have not yet been heard from again.
    down: BTreeSet<String>,
    /// Restarted nodes: restart time, waiting for their first message.
    restarted: BTreeMap<String, u64>,
    downtime: Downtime,
    /// Tracking is not checked before this time (start-up, after a hold).
    settle_until_ns: u64,
    /// When teleop may resume after every node came back.
    resume_at_ns: Option<u64>,
    events: Vec<Event>,
    failures: Vec<String>,
    rrd: Option<RrdLog>,
    episodes: Option<Episodes>,
    recording: Option<recording::Recording>,
    operator: OperatorInputs,
    /// The operator asked for a hold: do not resume by ourselves.
    operator_hold: bool,
    /// When the e-stop was asked, until every follower acknowledged it.
    estop_at_ns: Option<u64>,
    /// The policy's chunks, when the run has one.
    policy: Option<PolicyWatch>,
    /// Links to other hosts.
    links: Vec<links::LinkWatch>,
    /// Links that are down: the policy behind them cannot be resumed.
    links_down: BTreeSet<String>,
    /// This host serves another host's world: it watches, it does not command.
    serving: bool,
    /// Declared last: dropped after every port made from it.
    _bus: Bus,
}

/// Starts the console on its own thread; returns once its subscribers exist,
/// so no node's first messages are missed.
pub fn spawn(
    setup: Setup,
    shared: Arc<Shared>,
    opts: ConsoleOptions,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<ConsoleSummary>>> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let handle = std::thread::Builder::new().name("console".into()).spawn(move || {
        let mut console = match Console::new(setup, shared, opts) {
            Ok(c) => {
                let _ = ready_tx.send(Ok(()));
                c
            }
            Err(e) => {
                let _ = ready_tx.send(Err(format!("{e:#}")));
                return Err(e);
            }
        };
        console.run()
    })?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => anyhow::bail!("{e}"),
        Err(_) => anyhow::bail!("the console thread ended during start-up"),
    }
}

impl Console {
    fn new(setup: Setup, shared: Arc<Shared>, mut opts: ConsoleOptions) -> anyhow::Result<Self> {
        let bus = Bus::open(setup.name(), "console")?;
        // A host serving another's world watches what crosses the link; the
        // world's own console (over there) pairs, commands and checks.
        let serving = setup.serves_remote_world();
        let mut followers = Vec::new();
        for f in setup.followers() {
            // A calibrated CAN arm reports in calibrated units, within its calibrated limits.
            // (Its calibration files live on the world's host, not on one serving it.)
            let limits = match setup.arm(&f.name).filter(|a| a.can.is_some() && !serving) {
                Some(a) => {
                    crate::nodes::can::calibration(&setup, crate::nodes::can::arm_id(a), &a.lower, &a.upper)?.limits()
                }
                None => JointLimits::new(f.lower, f.upper)?,
            };
            followers.push(Follower {
                limits,
                gripper: f.gripper,
                states: bus.subscriber(&topic::arm_state(&f.name))?,
                commands: bus.publisher(&topic::arm_command(&f.name))?,
                latest: None,
                hold_reported: false,
                fault_reported: false,
                estop_acknowledged: false,
                name: f.name,
                node: f.node,
            });
        }
        let mut leaders = Vec::new();
        for l in setup.leader_arms().into_iter().filter(|_| !serving) {
            leaders.push(Leader {
                states: bus.subscriber(&topic::arm_state(&l.name))?,
                latest: None,
                name: l.name,
                node: l.node,
            });
        }
        let mut cameras = Vec::new();
        let rates: Vec<(String, f64)> = setup.cameras().iter().map(|c| (c.name.clone(), c.fps)).collect();
        let camera_sync = camera_sync::CameraSync::new(&rates);
        // Depth streams are watched (rate, stalls, drops) after the colour ones.
        for c in setup.cameras().into_iter().chain(setup.depth_streams()) {
            cameras.push(Camera {
                frames: bus.slice_subscriber(&topic::camera_frame(&c.name))?,
                name: c.name,
                node: c.node,
            });
        }
        // With a recording, the recorder counts the episodes; the sim plays on.
        let sim_episodes = if setup.record.is_some() { None } else { opts.episodes };
        let episodes = match setup.sim.as_ref().filter(|_| !serving) {
            Some(sim) => Some(Episodes::new(&bus, sim, setup.control_hz, sim_episodes)?),
            None => None,
        };
        let recording = match &setup.record {
            Some(r) => Some(recording::Recording::new(&bus, &r.dir)?),
            None => None,
        };
        let pairs = setup
            .teleop
            .iter()
            .filter(|_| !serving)
            .map(|p| {
                let leader = leaders.iter().position(|l| &l.name == p.leader.get_ref()).expect("checked by Setup");
                let follower =
                    followers.iter().position(|f| &f.name == p.follower.get_ref()).expect("checked by Setup");
                Pair {
                    leader,
                    follower,
                    gripper: p.gripper,
                    tracking: TrackingReport {
                        leader: p.leader.get_ref().clone(),
                        follower: p.follower.get_ref().clone(),
                        ..Default::default()
                    },
                    error_sum: 0.0,
                }
            })
            .collect();
        let rrd = match &opts.rrd {
            Some(path) => Some(RrdLog::create(path, setup.name(), opts.start_ns, setup.rrd.image_hz)?),
            None => None,
        };
        let mode_out = bus.publisher(topic::CONTROL_MODE)?;
        let policy = match &setup.policy {
            Some(_) => Some(PolicyWatch::new(&bus, &setup)?),
            None => None,
        };
        let links = setup
            .bridge
            .iter()
            .map(|b| {
                let behind_policy = setup.policy.as_ref().and_then(|p| p.remote.as_deref()) == Some(b.name.get_ref());
                links::LinkWatch::new(&bus, b.name.get_ref(), b.quiet_timeout_ms, behind_policy)
            })
            .collect::<Result<_, _>>()?;
        let settle_until_ns = opts.start_ns + (setup.checks.settle_s * 1e9) as u64;
        let wake = bus.wake_listener()?;
        let control = std::mem::replace(&mut opts.control, Control::None);
        let operator = OperatorInputs::new(&foresight_runtime::bus::run_dir(setup.name()), control, opts.start_ns)
            .with_window(opts.window.take());
        tracing::info!("e-stop: SIGUSR1 to pid {}, or create {}", std::process::id(), operator.estop_file().display());
        let mut console = Console {
            _bus: bus,
            wake,
            setup,
            opts,
            shared,
            followers,
            leaders,
            cameras,
            camera_sync,
            pairs,
            mode_out,
            mode: Mode::Hold,
            down: BTreeSet::new(),
            restarted: BTreeMap::new(),
            downtime: Downtime::new(),
            settle_until_ns,
            resume_at_ns: None,
            events: Vec::new(),
            failures: Vec::new(),
            rrd,
            episodes,
            recording,
            operator,
            operator_hold: false,
            estop_at_ns: None,
            policy,
            links,
            links_down: BTreeSet::new(),
            serving,
        };
        let first = console.setup.initial_mode();
        console.set_mode(first, "run started")?;
        Ok(console)
    }
}

impl Console {
    fn t_s(&self, t_ns: u64) -> f64 {
        foresight_runtime::clock::seconds_since(self.opts.start_ns, t_ns)
    }

    fn event(&mut self, t_ns: u64, what: &str, node: &str, detail: &str) {
        let text = [what, node, detail].iter().filter(|s| !s.is_empty()).copied().collect::<Vec<_>>().join(": ");
        tracing::info!("{text}");
        self.events.push(Event {
            t_s: self.t_s(t_ns),
            what: what.to_string(),
            node: node.to_string(),
            detail: detail.to_string(),
        });
        if let Some(rrd) = &self.rrd {
            if let Err(e) = rrd.event(t_ns, &text) {
                tracing::warn!("rrd: {e:#}");
            }
        }
    }

    fn set_mode(&mut self, mode: Mode, reason: &str) -> anyhow::Result<()> {
        if self.serving {
            // The world's console decides the mode; its messages arrive over the bridge.
            return Ok(());
        }
        self.mode = mode;
        self.mode_out.publish(ControlMode::new(mode, reason))?;
        if let (Mode::Policy, Some(p)) = (mode, self.policy.as_mut()) {
            p.entered = true;
        }
        if mode == Mode::Hold {
            for f in &mut self.followers {
                f.commands.publish(ArmCommand::hold())?;
            }
        }
        self.event(now_ns(), &format!("mode {}", mode.as_str()), "", reason);
        Ok(())
    }

    fn run(&mut self) -> anyhow::Result<ConsoleSummary> {
        while !self.shared.stopping() {
            self.wake.wait(Duration::from_millis(5));
            // Late (or restarted) nodes get the current mode from the history.
            self.mode_out.update_connections()?;
            for ev in self.shared.take_events() {
                self.on_supervisor(ev)?;
            }
            for request in self.operator.poll(now_ns()) {
                self.on_operator(request)?;
            }
            self.poll_streams()?;
            self.poll_links()?;
            self.maybe_resume()?;
            self.poll_episodes()?;
            self.poll_recording()?;
        }
        // Leave the followers holding (or e-stopped) before their nodes stop.
        if matches!(self.mode, Mode::Teleop | Mode::Policy) {
            self.set_mode(Mode::Hold, "run stopping")?;
        }
        self.poll_streams()?;
        self.summary()
    }

    fn on_supervisor(&mut self, ev: SupervisorEvent) -> anyhow::Result<()> {
        match ev {
            SupervisorEvent::Down { node, at_ns, exit } => {
                self.event(at_ns, "node down", &node, &exit);
                self.downtime.entry(node.clone()).or_default().push((at_ns, u64::MAX));
                self.restarted.remove(&node);
                if let (RECORDER, Some(rec)) = (node.as_str(), self.recording.as_mut()) {
                    // The arms do not need the recorder: they go on; only
                    // the episode it was recording is lost.
                    if let Some(episode) = rec.recorder_down() {
                        self.event(at_ns, "episode lost", &node, &format!("episode {episode} was recording"));
                    }
                    return Ok(());
                }
                self.down.insert(node.clone());
                self.resume_at_ns = None;
                // A policy does not resume by itself after a crash: an operator says so.
                if matches!(self.mode, Mode::Teleop | Mode::Policy) {
                    self.set_mode(Mode::Hold, &format!("node `{node}` died"))?;
                }
            }
            SupervisorEvent::Restarted { node, at_ns } => {
                self.event(at_ns, "node restarted", &node, "");
                self.restarted.insert(node, at_ns);
            }
        }
        Ok(())
    }

    /// `node` published a message at `at_ns`: is it back after a restart?
    /// (Publish time, not receive time: a sample the dead process left in a
    /// queue must not count as the new process being up.)
    fn heard_from(&mut self, node: &str, at_ns: u64) -> anyhow::Result<()> {
        let Some(&restart_ns) = self.restarted.get(node) else {
            return Ok(());
        };
        if at_ns < restart_ns {
            return Ok(());
        }
        self.restarted.remove(node);
        let was_holding = self.down.remove(node);
        if let Some(last) = self.downtime.get_mut(node).and_then(|v| v.last_mut()) {
            last.1 = at_ns;
        }
        self.event(at_ns, "node back", node, "");
        if was_holding && self.down.is_empty() {
            self.resume_at_ns = Some(at_ns + (self.setup.hold_after_restart_s * 1e9) as u64);
        }
        Ok(())
    }

    /// Teleop resumes once every node is back and the hold time has passed.
    fn maybe_resume(&mut self) -> anyhow::Result<()> {
        let now = now_ns();
        match self.resume_at_ns {
            Some(at) if now >= at && self.down.is_empty() => {
                self.resume_at_ns = None;
                if self.mode == Mode::Hold && !self.operator_hold && !self.pairs.is_empty() && !self.shared.stopping() {
                    self.settle_until_ns = now + (self.setup.checks.settle_s * 1e9) as u64;
                    self.set_mode(Mode::Teleop, "all nodes back")?;
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn poll_streams(&mut self) -> anyhow::Result<()> {
        for i in 0..self.cameras.len() {
            while let Some(frame) = self.cameras[i].frames.try_recv()? {
                let h = *frame.header();
                let logged = self
                    .setup
                    .rrd
                    .cameras
                    .as_ref()
                    .is_none_or(|c| c.iter().any(|n| n.get_ref() == &self.cameras[i].name));
                let depth = h.format == PixelFormat::Depth16;
                if let (Some(rrd), true) = (&mut self.rrd, logged) {
                    let (name, t) = (&self.cameras[i].name, h.header.timestamp_ns);
                    match depth {
                        true => rrd.depth(name, t, h.width, h.height, frame.bytes())?,
                        false => rrd.image(name, t, h.width, h.height, frame.bytes())?,
                    }
                }
                drop(frame);
                if let (Some(sync), false) = (&mut self.camera_sync, depth) {
                    sync.frame(i, h.header.timestamp_ns, now_ns());
                }
                let node = self.cameras[i].node.clone();
                self.heard_from(&node, h.header.publish_ns)?;
            }
        }
        for i in 0..self.leaders.len() {
            let mut fresh = None;
            while let Some(s) = self.leaders[i].states.try_recv()? {
                if let Some(rrd) = &self.rrd {
                    rrd.joints(&self.leaders[i].name, s.header.timestamp_ns, s.positions())?;
                }
                self.leaders[i].latest = Some(s);
                fresh = Some(s.header.publish_ns);
            }
            if let Some(published) = fresh {
                let node = self.leaders[i].node.clone();
                self.heard_from(&node, published)?;
                if self.mode == Mode::Teleop {
                    self.send_teleop(i)?;
                }
            }
        }
        if let Some(p) = &mut self.policy {
            p.poll(self.rrd.as_ref())?;
        }
        for i in 0..self.followers.len() {
            while let Some(s) = self.followers[i].states.try_recv()? {
                if let Some(rrd) = &self.rrd {
                    rrd.joints(&self.followers[i].name, s.header.timestamp_ns, s.positions())?;
                }
                self.check_follower(i, &s);
                self.followers[i].latest = Some(s);
                let node = self.followers[i].node.clone();
                self.heard_from(&node, s.header.publish_ns)?;
            }
        }
        Ok(())
    }

    fn poll_recording(&mut self) -> anyhow::Result<()> {
        let Some(rec) = self.recording.as_mut() else { return Ok(()) };
        let news = rec.poll()?;
        if let Some(at_ns) = news.heard_ns {
            self.heard_from(RECORDER, at_ns)?;
        }
        // One event per episode, even when several were saved between polls.
        for n in news.saved {
            let detail = format!("{n} saved; {:.3} s from stop to saved", news.last_save_s);
            self.event(now_ns(), "episode saved", "recorder", &detail);
        }
        if news.failed {
            let msg = "the recording failed (see the recorder's log); the episodes saved before are intact".to_string();
            if !self.failures.contains(&msg) {
                self.failures.push(msg);
                self.shared.finish();
            }
        } else if news.done {
            self.shared.finish();
        }
        Ok(())
    }

    fn poll_episodes(&mut self) -> anyhow::Result<()> {
        let Some(eps) = self.episodes.as_mut() else { return Ok(()) };
        let (finished, done) = eps.poll()?;
        if let Some(r) = finished {
            // The next episode starts with a reset: the followers jump back
            // to the start pose, which is not a tracking error.
            self.settle_until_ns = now_ns() + (self.setup.checks.settle_s * 1e9) as u64;
            let what = if r.success { "episode succeeded" } else { "episode failed" };
            let detail = format!(
                "episode {} seed {} reward {} in {:.1} s (real-time factor {:.2})",
                r.index, r.seed, r.max_reward, r.seconds, r.realtime_factor
            );
            self.event(now_ns(), what, "", &detail);
        }
        if done {
            self.shared.finish();
        }
        Ok(())
    }

    /// Leader state → follower command, for every pair this leader drives.
    fn send_teleop(&mut self, leader: usize) -> anyhow::Result<()> {
        let Some(state) = self.leaders[leader].latest else {
            return Ok(());
        };
        for p in self.pairs.iter().filter(|p| p.leader == leader) {
            let mut q = state.positions().to_vec();
            if let Some(map) = p.gripper {
                map.apply(&mut q);
            }
            let mut cmd = ArmCommand::position_target(&q);
            cmd.header.timestamp_ns = state.header.timestamp_ns;
            self.followers[p.follower].commands.publish(cmd)?;
        }
        Ok(())
    }
}

impl Drop for Console {
    fn drop(&mut self) {
        if let Some(rrd) = self.rrd.take() {
            let _ = rrd.finish().context("rrd");
        }
    }
}
