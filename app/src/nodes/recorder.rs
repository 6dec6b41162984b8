//! The recorder node: follower states, the commands sent to them (the
//! actions) and camera frames in; a LeRobotDataset v3.0 out, one episode at
//! a time, with a reset period between episodes. When to begin, save or
//! discard an episode is [`EpisodePhases`]'s decision; this file reads the
//! bus and writes the dataset.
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
use foresight_runtime::bus::{topic, Bus, Publisher, SliceSubscriber, Subscriber, WakeListener};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::episode_phases::{Command, DiscardReason, EpisodePhases, EpisodePlan, Inputs, Phase, Step};
use foresight_runtime::msg::{
    recorder_command, recorder_state, ArmCommand, ArmState, FrameHeader, RecorderControl, RecorderStatus,
};
use foresight_runtime::setup::Setup;

use super::sim_rows::{SimEpisodes, SimRow, SimRows};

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
    /// The latest frame's capture time.
    latest_ns: u64,
    /// Its frame period.
    period_ns: u64,
}

impl Camera {
    fn keep(&mut self, f: &foresight_runtime::bus::SliceSample<FrameHeader>) {
        self.latest = Some(f.bytes().to_vec());
        self.latest_ns = f.header().header.timestamp_ns;
    }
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

pub fn run(bus: &Bus, setup: &Setup, opts: &Options) -> anyhow::Result<()> {
    let (spec, arm_names) = dataset_spec(setup)?;
    let r = setup.recorder.clone();
    let video = VideoSettings { preset: r.preset.clone(), crf: r.crf, ..VideoSettings::default() };
    foresight_data::video::preload()?;
    let writer = DatasetWriter::open(&opts.dir, spec.clone(), video)?;
    let already = writer.totals().episodes;
    let writer = Arc::new(Mutex::new(writer));
    let mut cameras = Vec::new();
    let streams = setup.cameras();
    for c in &spec.cameras {
        let fps = streams.iter().find(|s| s.name == c.name).map_or(spec.fps as f64, |s| s.fps);
        cameras.push(Camera {
            frames: bus.slice_subscriber(&topic::camera_frame(&c.name))?,
            latest: None,
            latest_ns: 0,
            period_ns: (1e9 / fps.max(1.0)) as u64,
        });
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

    // Episodes this run saved before (when this recorder is a restarted one).
    let saved_before = (already as u64).saturating_sub(opts.base) as u32;
    if saved_before > 0 {
        tracing::info!("restarted: the run saved {saved_before} episodes before; going on with the next");
    }
    let plan = EpisodePlan {
        episode_s: r.episode_s,
        reset_s: r.reset_s,
        episodes: opts.episodes,
        sim: setup.sim.is_some(),
        discard_camera_loss: r.camera_loss == foresight_runtime::setup::CameraLoss::Discard,
    };
    let mut phases = EpisodePhases::new(plan, saved_before, now_ns());
    let mut ep: Option<Box<EpisodeRecorder>> = None;
    let mut saving: Option<JoinHandle<anyhow::Result<EpisodeSummary>>> = None;
    let mut last_save_s = 0.0f32;
    let mut ticker = Ticker::new(spec.fps as f64);
    // First-camera frames waiting for the other cameras' frames of their instant.
    let mut pending = PendingRows::new(spec.fps as f64);
    let mut last_status = Instant::now() - Duration::from_secs(1);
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
                    phases.saved();
                    last_save_s = s.save_s as f32;
                    log_saved(&s);
                }
                Err(e) => failed = Some(format!("{e:#}")),
            }
        }
        if let Some(e) = &failed {
            // The episode in progress goes; what was saved stays as it was.
            if let Some(ep) = ep.take() {
                writer.lock().expect("writer").abandon(*ep);
            }
            if let Some(h) = saving.take() {
                if h.join().expect("save thread").is_ok() {
                    phases.saved();
                }
            }
            let saved = phases.saved_count();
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
        if signals::stop_requested() || phases.finished() {
            break;
        }

        let mut inputs = Inputs::default();
        while let Some(c) = control.try_recv()? {
            if c.command == recorder_command::SET_TASK {
                task = c.task_text().to_string();
                tracing::info!("task from the next episode on: {task}");
            } else {
                inputs.command = Command::from_code(c.command).or(inputs.command);
            }
        }
        match (phases.phase(), ep.as_mut()) {
            (Phase::Recording { since_ns }, Some(e)) => {
                // Sim rows are stamped with the sim's clock, from 0.
                let start_ns = if sim.is_some() { 0 } else { since_ns };
                let recorded = match sim.as_mut() {
                    Some(s) => record_sim_steps(s, e, &mut sim_rows, &mut cameras, &mut arms, &wake)?,
                    None => {
                        let rows = if cameras.is_empty() {
                            ticker.wait();
                            drain(&mut cameras, &mut arms)?;
                            vec![(now_ns(), None)]
                        } else {
                            wake.wait(Duration::from_millis(5));
                            poll_rows(&mut cameras, &mut arms, &mut pending)?
                        };
                        let end_ns = start_ns + (r.episode_s * 1e9) as u64;
                        record_rows(e, rows, start_ns, end_ns, &mut cameras, &arms)?
                    }
                };
                match recorded {
                    Ok(over) => inputs.episode_over = over,
                    Err(err) => {
                        failed = Some(format!("{err:#}"));
                        continue;
                    }
                }
                inputs.episode_empty = e.is_empty();
                inputs.camera_lost = e.stale_camera_frames() > 0;
            }
            (Phase::Resetting { .. }, _) => {
                wake.wait(Duration::from_millis(10));
                match sim.as_mut() {
                    Some(s) => {
                        // The next episode's first step must still be queued when it begins.
                        feed(&mut sim_rows, &mut cameras, &mut arms)?;
                        inputs.sim_episode_began = s.next_episode_began()?;
                    }
                    None => drain(&mut cameras, &mut arms)?,
                }
            }
            _ => {
                wake.wait(Duration::from_millis(10));
                drain(&mut cameras, &mut arms)?;
            }
        }
        match phases.tick(now_ns(), &inputs) {
            Step::Wait | Step::Finish => {}
            Step::Begin => {
                sim_rows.reset();
                let e = writer.lock().expect("writer").begin(&task)?;
                tracing::info!("recording episode {} ({task})", e.index);
                ep = Some(Box::new(e));
            }
            Step::Discard(why) => {
                let e = ep.take().context("an episode to discard")?;
                match why {
                    DiscardReason::Asked => tracing::info!("episode {} discarded", e.index),
                    DiscardReason::CameraLost => tracing::warn!(
                        "episode {} discarded: a camera stopped delivering during it ({} rows with a stale frame; [recorder] camera_loss = \"discard\")",
                        e.index,
                        e.stale_camera_frames()
                    ),
                    _ => tracing::info!("episode {} stopped before its first frame: discarded", e.index),
                }
                writer.lock().expect("writer").discard(*e)?;
            }
            Step::Save => {
                let e = ep.take().context("an episode to save")?;
                if let Some(prev) = saving.take() {
                    // Saves go in order; the previous one is long done by now.
                    match prev.join().expect("save thread") {
                        Ok(_) => phases.saved(),
                        Err(err) => {
                            failed = Some(format!("{err:#}"));
                            continue;
                        }
                    }
                }
                tracing::info!("episode {} stopped after {} frames; saving", e.index, e.len());
                let w = writer.clone();
                saving = Some(std::thread::spawn(move || {
                    let finished = e.finish()?;
                    Ok(w.lock().expect("writer").commit(finished)?)
                }));
            }
        }
        if last_status.elapsed() >= Duration::from_millis(100) {
            last_status = Instant::now();
            let (state, remaining) = phases.status(now_ns());
            let (episode, frames) = ep.as_ref().map_or((0, 0), |e| (e.index, e.len()));
            publish_status(&mut status_out, state, episode, frames, phases.saved_count(), remaining, last_save_s)?;
        }
    }
    // Stopping: an episode in progress is saved if it has a second of data.
    if let Some(e) = ep.take() {
        match phases.stop(e.duration_s()) {
            Some(Step::Save) => {
                tracing::info!("run stopping: saving the episode in progress ({} frames)", e.len());
                let finished = e.finish()?;
                writer.lock().expect("writer").commit(finished)?;
                phases.saved();
            }
            _ => writer.lock().expect("writer").discard(*e)?,
        }
    }
    if let Some(prev) = saving.take() {
        prev.join().expect("save thread")?;
        phases.saved();
    }
    let saved = phases.saved_count();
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

/// Whether the episode's data reached its end, or the dataset's error (the
/// recording fails, what was saved stays); the outer error is the bus's.
type Recorded = anyhow::Result<bool>;

fn log_saved(s: &EpisodeSummary) {
    tracing::info!(
        "episode {} saved: {} frames, {:.2} s, {} off-period frames (max period error {:.1} ms), {} rows with a stalled camera's frame, saved {:.3} s after stop",
        s.index,
        s.frames,
        s.duration_s,
        s.off_period_frames,
        s.max_period_error_s * 1e3,
        s.stale_camera_frames,
        s.save_s
    );
}

/// A simulated episode's new steps into `ep`; whether the sim's episode is over.
fn record_sim_steps(
    sim: &mut SimEpisodes,
    ep: &mut EpisodeRecorder,
    sim_rows: &mut SimRows,
    cameras: &mut [Camera],
    arms: &mut [Arm],
    wake: &WakeListener,
) -> anyhow::Result<Recorded> {
    wake.wait(Duration::from_millis(5));
    // Statuses first: every message of their steps is queued by then.
    let (steps, over) = sim.steps()?;
    if let Some(st) = steps.first() {
        ep.set_sim_seed(st.seed);
    }
    feed(sim_rows, cameras, arms)?;
    let period = sim.period_ns;
    let mut done: Vec<SimRow> = steps
        .iter()
        .filter_map(|st| sim_rows.step(st.step as u64 * period, st.header.timestamp_ns, st.header.publish_ns))
        .collect();
    if over {
        done.extend(sim_rows.finish());
    }
    for row in done {
        let images: Vec<&[u8]> = row.images.iter().map(|f| f.as_slice()).collect();
        if let Err(e) = ep.add_frame(row.t_ns, &row.state, &row.action, &images) {
            return Ok(Err(e.into()));
        }
    }
    Ok(Ok(over))
}

/// Rows at the first camera's capture times (or the node's clock) into
/// `ep`, from `start_ns` until `end_ns`; whether a row reached `end_ns`.
fn record_rows(
    ep: &mut EpisodeRecorder,
    rows: Vec<(u64, Option<Vec<u8>>)>,
    start_ns: u64,
    end_ns: u64,
    cameras: &mut [Camera],
    arms: &[Arm],
) -> anyhow::Result<Recorded> {
    for (t, first) in rows {
        // Frames captured before the episode began (queued while it was set up) belong to the reset.
        if t < start_ns {
            continue;
        }
        if t >= end_ns {
            return Ok(Ok(true));
        }
        if let Some(bytes) = first {
            cameras[0].latest = Some(bytes);
            cameras[0].latest_ns = t;
        }
        let (Some(state), Some(images)) = (joined(arms, |a| a.state.as_deref()), images(cameras)) else {
            continue;
        };
        let action = joined(arms, |a| a.action.as_deref().or(a.state.as_deref())).unwrap_or_else(|| state.clone());
        if let Err(e) = ep.add_frame(t, &state, &action, &images) {
            return Ok(Err(e.into()));
        }
        // A camera whose newest frame is a period and a half older than the
        // row has stopped delivering: its frame in this row is stale.
        if cameras[1..].iter().any(|c| c.latest_ns + c.period_ns * 3 / 2 < t) {
            ep.note_stale_camera_frame();
        }
    }
    Ok(Ok(false))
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
            c.keep(&f);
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

/// New frames of the first camera are rows: their capture times. A row
/// waits for the other cameras' frames of its instant (cameras at one rate
/// capture together, `Ticker::aligned`, but deliver a little apart), at
/// most a period; the arms are brought up to date first.
struct PendingRows {
    frames: std::collections::VecDeque<(u64, Vec<u8>)>,
    period_ns: u64,
}

impl PendingRows {
    fn new(fps: f64) -> Self {
        Self { frames: Default::default(), period_ns: (1e9 / fps.max(1.0)) as u64 }
    }

    /// Whether the row at `t` can be made: every other camera (latest
    /// capture, period) has a frame from within half its period before it,
    /// or the row has waited a period.
    fn ready(&self, t: u64, others: &[(u64, u64)], now: u64) -> bool {
        let arrived = others.iter().all(|(latest, period)| latest + period / 2 >= t);
        arrived || now >= t + self.period_ns
    }
}

fn poll_rows(
    cameras: &mut [Camera],
    arms: &mut [Arm],
    pending: &mut PendingRows,
) -> anyhow::Result<Vec<(u64, Option<Vec<u8>>)>> {
    poll_arms(arms)?;
    for c in cameras.iter_mut().skip(1) {
        if let Some(f) = c.frames.latest()? {
            c.keep(&f);
        }
    }
    // Usually one; more if this loop fell behind.
    while let Some(f) = cameras[0].frames.try_recv()? {
        pending.frames.push_back((f.header().header.timestamp_ns, f.bytes().to_vec()));
    }
    let mut rows = Vec::new();
    let now = now_ns();
    let others: Vec<(u64, u64)> = cameras[1..].iter().map(|c| (c.latest_ns, c.period_ns)).collect();
    while let Some(&(t, _)) = pending.frames.front() {
        if !pending.ready(t, &others, now) {
            break;
        }
        let (t, bytes) = pending.frames.pop_front().expect("checked");
        rows.push((t, Some(bytes)));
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

#[cfg(test)]
mod tests {
    use super::PendingRows;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_row_waits_for_the_other_cameras_frames_of_its_instant_at_most_a_period() {
        let p = PendingRows::new(30.0);
        let t = 1_000 * MS;
        // The others' latest are the previous instant's: wait.
        let period = 33 * MS;
        assert!(!p.ready(t, &[(t - 33 * MS, period), (t, period)], t + MS));
        // Both delivered this instant's (a little after or before t): go.
        assert!(p.ready(t, &[(t + MS, period), (t - MS, period)], t + 2 * MS));
        // A 15 fps camera's frame 30 ms before is its nearest.
        assert!(p.ready(t, &[(t - 30 * MS, 2 * period)], t + MS));
        // A camera that stalls holds a row a period at most.
        assert!(p.ready(t, &[(t - 200 * MS, period), (t, period)], t + 34 * MS));
        assert!(p.ready(t, &[], t));
    }
}
