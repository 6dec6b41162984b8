//! The recorder node: follower states, the commands sent to them (the
//! actions) and camera frames in; a LeRobotDataset v3.0 out, one episode at
//! a time, with a reset period between episodes.
//!
//! A row is made for every frame of the first recorded camera, at that
//! frame's measured capture time, with the latest frame of every other
//! camera and the latest state and command of every follower. Without
//! cameras, rows come at `fps` on this node's clock. Videos encode while the
//! episode records; saving after "stop" only flushes and moves files.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use foresight_data::v3::{CameraSpec, DatasetSpec, DatasetWriter, EpisodeRecorder, EpisodeSummary};
use foresight_data::video::VideoSettings;
use foresight_drivers::sim::EPISODE_STEPS;
use foresight_runtime::bus::{topic, Bus, Publisher, SliceSubscriber, Subscriber};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{
    recorder_command, recorder_state, ArmCommand, ArmState, FrameHeader, RecorderControl, RecorderStatus, SimStatus,
};
use foresight_runtime::setup::Setup;

use super::sim_rows::{SimRow, SimRows};

use crate::signals;

/// What the launcher passes to the recorder node.
pub struct Options {
    pub dir: PathBuf,
    /// The dataset's episodes when the run began: a restarted recorder
    /// counts the run's episodes from there.
    pub base: u64,
    /// Stop once the run has saved this many.
    pub episodes: Option<u32>,
}

impl Options {
    pub fn from_args(args: &super::NodeArgs) -> anyhow::Result<Self> {
        let dir = args.record_dir.clone().context("the recorder node is started by `foresight run --record DIR`")?;
        Ok(Self { dir, base: args.record_base, episodes: args.record_episodes })
    }
}

struct Camera {
    frames: SliceSubscriber<FrameHeader>,
    latest: Option<Vec<u8>>,
}

struct Arm {
    states: Subscriber<ArmState>,
    commands: Subscriber<ArmCommand>,
    state: Option<Vec<f32>>,
    action: Option<Vec<f32>>,
}

/// The dataset's features for this setup.
fn dataset_spec(setup: &Setup) -> anyhow::Result<(DatasetSpec, Vec<String>)> {
    let r = &setup.recorder;
    let all = setup.cameras();
    let cameras: Vec<_> = match &r.cameras {
        Some(names) => names
            .iter()
            .map(|n| all.iter().find(|c| &c.name == n.get_ref()).cloned().context("checked by the setup"))
            .collect::<anyhow::Result<_>>()?,
        None => all,
    };
    let camera_fps = cameras.first().map(|c| match setup.camera(&c.name) {
        Some(spec) => spec.fps,
        None => setup.control_hz / setup.sim.as_ref().and_then(|s| s.camera.as_ref()).map_or(1, |c| c.every) as f64,
    });
    // A simulated setup has a row per sim step.
    let native = if setup.sim.is_some() { Some(setup.control_hz) } else { camera_fps };
    let fps = r.fps.unwrap_or_else(|| native.unwrap_or(setup.control_hz).round() as u32);
    let names = setup.joint_names();
    let followers = setup.followers();
    let spec = DatasetSpec {
        fps,
        robot_type: setup.robot_type(),
        state_names: names.clone(),
        action_names: names,
        cameras: cameras
            .iter()
            .map(|c| CameraSpec { name: c.name.clone(), width: c.width, height: c.height })
            .collect(),
    };
    Ok((spec, followers.into_iter().map(|f| f.name).collect()))
}

enum Phase {
    /// `start_ns`: frames captured before it (queued while the episode was
    /// being set up) belong to the reset, not to the episode.
    Recording {
        ep: Box<EpisodeRecorder>,
        started: Instant,
        start_ns: u64,
    },
    Resetting {
        until: Instant,
    },
    Done,
}

pub fn run(bus: &Bus, setup: &Setup, opts: &Options) -> anyhow::Result<()> {
    let (spec, arm_names) = dataset_spec(setup)?;
    let r = setup.recorder.clone();
    let video = VideoSettings { preset: r.preset.clone(), crf: r.crf, ..VideoSettings::default() };
    foresight_data::video::preload()?;
    let writer = DatasetWriter::open(&opts.dir, spec.clone(), video)?;
    let already = writer.totals().episodes;
    let writer = Arc::new(Mutex::new(writer));
    let mut cameras = Vec::new();
    for c in &spec.cameras {
        cameras.push(Camera { frames: bus.slice_subscriber(&topic::camera_frame(&c.name))?, latest: None });
    }
    let mut arms = Vec::new();
    for name in &arm_names {
        arms.push(Arm {
            states: bus.subscriber(&topic::arm_state(name))?,
            commands: bus.subscriber(&topic::arm_command(name))?,
            state: None,
            action: None,
        });
    }
    let mut control = bus.subscriber::<RecorderControl>(topic::RECORDER_CONTROL)?;
    let mut status_out: Publisher<RecorderStatus> = bus.publisher(topic::RECORDER_STATUS)?;
    let wake = bus.wake_listener()?;
    tracing::info!(
        "recording into {} ({} episodes there): {} fps, {} cameras, {} state values; episodes of {} s, {} s reset",
        opts.dir.display(),
        already,
        spec.fps,
        spec.cameras.len(),
        spec.state_names.len(),
        r.episode_s,
        r.reset_s
    );

    let mut saving: Option<JoinHandle<anyhow::Result<EpisodeSummary>>> = None;
    // Episodes this run saved before (when this recorder is a restarted one).
    let mut saved = (already as u64).saturating_sub(opts.base) as u32;
    if saved > 0 {
        tracing::info!("restarted: the run saved {saved} episodes before; going on with the next");
    }
    let mut last_save_s = 0.0f32;
    let mut ticker = Ticker::new(spec.fps as f64);
    let mut last_status = Instant::now() - Duration::from_secs(1);
    let mut phase = Phase::Resetting { until: Instant::now() };
    let mut stop_after = false;
    let mut failed = None;
    let mut sim = match &setup.sim {
        Some(_) => Some(SimEpisodes::new(bus, setup.control_hz)?),
        None => None,
    };
    // A simulated episode's rows, each step with its own states, frames and action.
    let mut sim_rows = SimRows::new(arms.len(), cameras.len());
    // A simulated task names itself unless the setup says otherwise.
    let mut task = match &setup.sim {
        Some(s) if r.task == foresight_runtime::setup::RecorderSpec::default().task => s.task.description().to_string(),
        _ => r.task.clone(),
    };

    loop {
        // A finished save: count it.
        if saving.as_ref().is_some_and(|h| h.is_finished()) {
            match saving.take().expect("checked").join().expect("save thread") {
                Ok(s) => {
                    saved += 1;
                    last_save_s = s.save_s as f32;
                    tracing::info!(
                        "episode {} saved: {} frames, {:.2} s, {} off-period frames (max period error {:.1} ms), saved {:.3} s after stop",
                        s.index,
                        s.frames,
                        s.duration_s,
                        s.off_period_frames,
                        s.max_period_error_s * 1e3,
                        s.save_s
                    );
                }
                Err(e) => failed = Some(format!("{e:#}")),
            }
        }
        if let Some(e) = &failed {
            // The episode in progress goes; what was saved stays as it was.
            if let Phase::Recording { ep, .. } = std::mem::replace(&mut phase, Phase::Done) {
                writer.lock().expect("writer").abandon(*ep);
            }
            if let Some(h) = saving.take() {
                if h.join().expect("save thread").is_ok() {
                    saved += 1;
                }
            }
            tracing::error!(
                "recording stopped: {e}; the episode in progress is dropped, the {saved} saved before are intact"
            );
            publish_status(&mut status_out, recorder_state::FAILED, 0, 0, saved, 0.0, last_save_s)?;
            // Stay up (reporting FAILED) until the run ends.
            while !signals::stop_requested() {
                std::thread::sleep(Duration::from_millis(50));
            }
            bail!("recording failed: {e}");
        }
        let target_reached = opts.episodes.is_some_and(|n| saved >= n);
        if signals::stop_requested() || (matches!(phase, Phase::Done) && saving.is_none()) {
            break;
        }

        let mut command = None;
        while let Some(c) = control.try_recv()? {
            if c.command == recorder_command::SET_TASK {
                task = c.task_text().to_string();
                tracing::info!("task from the next episode on: {task}");
            } else {
                command = Some(c.command);
            }
        }
        match &mut phase {
            Phase::Resetting { until } => {
                wake.wait(Duration::from_millis(10));
                match sim.is_some() {
                    // The next episode's first step must still be queued when it begins.
                    true => feed(&mut sim_rows, &mut cameras, &mut arms)?,
                    false => drain(&mut cameras, &mut arms)?,
                }
                let started = opts.episodes.map_or(0, |_| saved as usize + usize::from(saving.is_some()));
                let enough = opts.episodes.is_some_and(|n| started >= n as usize) || target_reached;
                // Stop (or discard-and-stop) during the reset ends the recording here.
                stop_after |= matches!(command, Some(recorder_command::STOP) | Some(recorder_command::DISCARD));
                if stop_after || enough {
                    phase = Phase::Done;
                } else if match sim.as_mut() {
                    Some(s) => s.next_episode_began()?,
                    None => Instant::now() >= *until,
                } {
                    sim_rows.reset();
                    let ep = writer.lock().expect("writer").begin(&task)?;
                    tracing::info!("recording episode {} ({task})", ep.index);
                    // Sim rows are stamped with the sim's clock, from 0.
                    let start_ns = if sim.is_some() { 0 } else { now_ns() };
                    phase = Phase::Recording { ep: Box::new(ep), started: Instant::now(), start_ns };
                }
            }
            Phase::Recording { ep, started, start_ns } => {
                let end_ns = match &sim {
                    Some(_) => u64::MAX,
                    None => *start_ns + (r.episode_s * 1e9) as u64,
                };
                let mut sim_over = false;
                let rows = if let Some(s) = sim.as_mut() {
                    wake.wait(Duration::from_millis(5));
                    // Statuses first: every message of their steps is queued by then.
                    let (steps, over) = s.steps()?;
                    sim_over = over;
                    if let Some(st) = steps.first() {
                        ep.set_sim_seed(st.seed);
                    }
                    feed(&mut sim_rows, &mut cameras, &mut arms)?;
                    let period = s.period_ns;
                    let mut done: Vec<SimRow> = steps
                        .iter()
                        .filter_map(|st| {
                            sim_rows.step(st.step as u64 * period, st.header.timestamp_ns, st.header.publish_ns)
                        })
                        .collect();
                    if over {
                        done.extend(sim_rows.finish());
                    }
                    for row in done {
                        let images: Vec<&[u8]> = row.images.iter().map(|f| f.as_slice()).collect();
                        if let Err(e) = ep.add_frame(row.t_ns, &row.state, &row.action, &images) {
                            failed = Some(format!("{e:#}"));
                            break;
                        }
                    }
                    Vec::new()
                } else if cameras.is_empty() {
                    ticker.wait();
                    drain(&mut cameras, &mut arms)?;
                    vec![(now_ns(), None)]
                } else {
                    wake.wait(Duration::from_millis(5));
                    poll_rows(&mut cameras, &mut arms)?
                };
                let mut over = false;
                for (t, first) in rows {
                    if t < *start_ns {
                        continue;
                    }
                    if t >= end_ns {
                        over = true;
                        break;
                    }
                    if let Some(bytes) = first {
                        cameras[0].latest = Some(bytes);
                    }
                    let (Some(state), images) = (joined(&arms, |a| a.state.as_deref()), images(&cameras)) else {
                        continue;
                    };
                    let action =
                        joined(&arms, |a| a.action.as_deref().or(a.state.as_deref())).unwrap_or_else(|| state.clone());
                    let Some(images) = images else { continue };
                    if let Err(e) = ep.add_frame(t, &state, &action, &images) {
                        failed = Some(format!("{e:#}"));
                        break;
                    }
                }
                // Without frames (a stalled camera) the wall clock ends it;
                // a simulated episode ends with the sim's.
                let over = match &sim {
                    Some(_) => sim_over,
                    None => over || started.elapsed().as_secs_f64() >= r.episode_s + 0.5,
                };
                let cmd = command.take();
                if failed.is_some() {
                    continue;
                }
                let ending = over || matches!(cmd, Some(recorder_command::NEXT) | Some(recorder_command::STOP));
                let discarding =
                    !ending && matches!(cmd, Some(recorder_command::RERECORD) | Some(recorder_command::DISCARD));
                if ending || discarding {
                    stop_after |=
                        cmd == Some(if discarding { recorder_command::DISCARD } else { recorder_command::STOP });
                    let Phase::Recording { ep, .. } = std::mem::replace(
                        &mut phase,
                        Phase::Resetting { until: Instant::now() + Duration::from_secs_f64(r.reset_s) },
                    ) else {
                        unreachable!()
                    };
                    if discarding || ep.is_empty() {
                        match discarding {
                            true => tracing::info!("episode {} discarded", ep.index),
                            // Nothing recorded (stopped at once): nothing to save.
                            false => tracing::info!("episode {} stopped before its first frame: discarded", ep.index),
                        }
                        writer.lock().expect("writer").discard(*ep)?;
                    } else {
                        if let Some(prev) = saving.take() {
                            // Saves go in order; the previous one is long done by now.
                            if let Err(e) = prev.join().expect("save thread") {
                                failed = Some(format!("{e:#}"));
                                continue;
                            }
                            saved += 1;
                        }
                        tracing::info!("episode {} stopped after {} frames; saving", ep.index, ep.len());
                        let w = writer.clone();
                        saving = Some(std::thread::spawn(move || {
                            let finished = ep.finish()?;
                            Ok(w.lock().expect("writer").commit(finished)?)
                        }));
                    }
                }
            }
            Phase::Done => {
                wake.wait(Duration::from_millis(10));
                drain(&mut cameras, &mut arms)?;
            }
        }
        if last_status.elapsed() >= Duration::from_millis(100) {
            last_status = Instant::now();
            let (state, episode, frames, remaining) = match &phase {
                Phase::Recording { ep, started, .. } => {
                    (recorder_state::RECORDING, ep.index, ep.len(), r.episode_s - started.elapsed().as_secs_f64())
                }
                Phase::Resetting { until } => {
                    (recorder_state::RESETTING, 0, 0, until.saturating_duration_since(Instant::now()).as_secs_f64())
                }
                Phase::Done => (recorder_state::DONE, 0, 0, 0.0),
            };
            let state =
                if state == recorder_state::DONE && saving.is_some() { recorder_state::RESETTING } else { state };
            publish_status(&mut status_out, state, episode, frames, saved, remaining, last_save_s)?;
        }
    }
    // Stopping: an episode in progress is saved if it has a second of data.
    if let Phase::Recording { ep, .. } = phase {
        if ep.duration_s() >= 1.0 {
            tracing::info!("run stopping: saving the episode in progress ({} frames)", ep.len());
            let finished = ep.finish()?;
            if let Some(prev) = saving.take() {
                prev.join().expect("save thread")?;
                saved += 1;
            }
            writer.lock().expect("writer").commit(finished)?;
            saved += 1;
        } else {
            writer.lock().expect("writer").discard(*ep)?;
        }
    }
    if let Some(prev) = saving.take() {
        prev.join().expect("save thread")?;
        saved += 1;
    }
    publish_status(&mut status_out, recorder_state::DONE, 0, 0, saved, 0.0, last_save_s)?;
    let drops: Vec<String> =
        spec.cameras.iter().zip(&cameras).map(|(c, s)| format!("{} {}", c.name, s.frames.stats().drops())).collect();
    tracing::info!(
        "recorder stopped: {saved} episodes saved in this run; frames it missed per camera: {}{}",
        drops.join(", "),
        match sim.is_some() {
            true => format!("; sim steps recorded without their own frame: {}", sim_rows.missed_frames),
            false => String::new(),
        }
    );
    Ok(())
}

fn publish_status(
    out: &mut Publisher<RecorderStatus>,
    state: u32,
    episode: usize,
    frames: usize,
    saved: u32,
    remaining_s: f64,
    last_save_s: f32,
) -> anyhow::Result<()> {
    let mut s = RecorderStatus {
        header: Default::default(),
        state,
        episode: episode as u32,
        frames: frames as u32,
        saved,
        remaining_s: remaining_s.max(0.0) as f32,
        last_save_s,
    };
    s.header.timestamp_ns = now_ns();
    out.publish(s)?;
    Ok(())
}

/// Keeps the latest of everything (between episodes).
fn drain(cameras: &mut [Camera], arms: &mut [Arm]) -> anyhow::Result<()> {
    for c in cameras.iter_mut() {
        if let Some(f) = c.frames.latest()? {
            c.latest = Some(f.bytes().to_vec());
        }
    }
    poll_arms(arms)
}

fn poll_arms(arms: &mut [Arm]) -> anyhow::Result<()> {
    for a in arms.iter_mut() {
        if let Some(s) = a.states.latest()? {
            a.state = Some(s.positions().to_vec());
        }
        if let Some(c) = a.commands.latest()? {
            if c.joint_count > 0 {
                a.action = Some(c.positions().to_vec());
            }
        }
    }
    Ok(())
}

/// New frames of the first camera are rows: their capture times. The other
/// cameras and the arms are brought up to date first.
fn poll_rows(cameras: &mut [Camera], arms: &mut [Arm]) -> anyhow::Result<Vec<(u64, Option<Vec<u8>>)>> {
    poll_arms(arms)?;
    for c in cameras.iter_mut().skip(1) {
        if let Some(f) = c.frames.latest()? {
            c.latest = Some(f.bytes().to_vec());
        }
    }
    let mut rows = Vec::new();
    // Usually one; more if this loop fell behind.
    while let Some(f) = cameras[0].frames.try_recv()? {
        rows.push((f.header().header.timestamp_ns, Some(f.bytes().to_vec())));
    }
    Ok(rows)
}

fn joined(arms: &[Arm], get: impl Fn(&Arm) -> Option<&[f32]>) -> Option<Vec<f32>> {
    let mut v = Vec::new();
    for a in arms {
        v.extend_from_slice(get(a)?);
    }
    Some(v)
}

fn images(cameras: &[Camera]) -> Option<Vec<&[u8]>> {
    cameras.iter().map(|c| c.latest.as_deref()).collect()
}

/// Everything queued for the sim's rows.
fn feed(rows: &mut SimRows, cameras: &mut [Camera], arms: &mut [Arm]) -> anyhow::Result<()> {
    for (i, a) in arms.iter_mut().enumerate() {
        while let Some(s) = a.states.try_recv()? {
            a.state = Some(s.positions().to_vec());
            rows.state(i, s);
        }
        while let Some(c) = a.commands.try_recv()? {
            rows.command(i, c);
        }
    }
    for (i, c) in cameras.iter_mut().enumerate() {
        while let Some(f) = c.frames.try_recv()? {
            rows.frame(i, f.header().header.timestamp_ns, f.bytes().to_vec());
        }
    }
    Ok(())
}

/// A simulated setup's episodes: one recorded episode per sim episode, one
/// row per sim step, stamped with the sim's clock (steps × period), so the
/// data is right however fast or slow the sim runs.
struct SimEpisodes {
    status: Subscriber<SimStatus>,
    period_ns: u64,
    /// The sim episode being recorded, and the last one recorded.
    current: Option<u32>,
    done: Option<u32>,
    last_step: u32,
    pending: Option<SimStatus>,
}

impl SimEpisodes {
    fn new(bus: &Bus, control_hz: f64) -> anyhow::Result<Self> {
        Ok(Self {
            status: bus.subscriber(topic::SIM_STATUS)?,
            period_ns: (1e9 / control_hz) as u64,
            current: None,
            done: None,
            last_step: 0,
            pending: None,
        })
    }

    /// The status put back last, else the next one on the bus.
    fn next(&mut self) -> anyhow::Result<Option<SimStatus>> {
        match self.pending.take() {
            Some(s) => Ok(Some(s)),
            None => Ok(self.status.try_recv()?),
        }
    }

    /// True once a sim episode this recorder has not recorded is under way.
    fn next_episode_began(&mut self) -> anyhow::Result<bool> {
        while let Some(s) = self.next()? {
            if s.episode != u32::MAX && Some(s.episode) != self.done && (s.step as usize) <= 1 {
                self.current = Some(s.episode);
                self.last_step = 0;
                // This step is the episode's first row.
                self.pending = Some(s);
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// The statuses of the steps taken since the last call, and whether the
    /// episode is over (all its steps, or the sim moved on).
    fn steps(&mut self) -> anyhow::Result<(Vec<SimStatus>, bool)> {
        let mut out = Vec::new();
        while let Some(s) = self.next()? {
            if Some(s.episode) != self.current {
                self.pending = Some(s);
                self.done = self.current;
                return Ok((out, true));
            }
            if s.step > self.last_step {
                out.push(s);
                self.last_step = s.step;
            }
            if s.step as usize > EPISODE_STEPS {
                self.done = self.current;
                return Ok((out, true));
            }
        }
        Ok((out, false))
    }
}
