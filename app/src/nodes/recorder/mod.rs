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
use foresight_runtime::bus::{topic, Bus, Publisher, Subscriber, WakeListener};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::episode_phases::{Command, DiscardReason, EpisodePhases, EpisodePlan, Inputs, Phase, Step};
use foresight_runtime::msg::{recorder_command, recorder_state, RecorderControl, RecorderStatus};
use foresight_runtime::setup::{CameraLoss, RecorderSpec, Setup};

mod rows;
mod sim_rows;
use rows::{drain, feed, poll_rows, record_rows, record_sim_steps, Arm, Camera, PendingRows};
use sim_rows::{SimEpisodes, SimRows};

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
    let mut node = RecorderNode::open(bus, setup, opts)?;
    loop {
        node.collect_finished_save();
        if let Some(e) = node.failed.take() {
            return node.fail(&e);
        }
        if signals::stop_requested() || node.phases.finished() {
            break;
        }
        node.step()?;
    }
    node.finish()
}

/// What the recorder holds between ticks.
struct RecorderNode {
    spec: DatasetSpec,
    /// How long an episode records (`[recorder] episode_s`).
    episode_ns: u64,
    writer: Arc<Mutex<DatasetWriter>>,
    cameras: Vec<Camera>,
    arms: Vec<Arm>,
    control: Subscriber<RecorderControl>,
    status_out: Publisher<RecorderStatus>,
    wake: WakeListener,
    phases: EpisodePhases,
    /// The episode being recorded.
    episode: Option<Box<EpisodeRecorder>>,
    /// The last episode's save, on its own thread.
    saving: Option<JoinHandle<anyhow::Result<EpisodeSummary>>>,
    last_save_s: f32,
    /// Rows on this node's clock when there is no camera.
    ticker: Ticker,
    /// First-camera frames waiting for the other cameras' frames of their instant.
    pending: PendingRows,
    last_status: Instant,
    /// The dataset's error that stops the recording (what was saved stays).
    failed: Option<String>,
    sim: Option<SimEpisodes>,
    /// A simulated episode's rows, each step with its own states, frames and action.
    sim_rows: SimRows,
    task: String,
}

impl RecorderNode {
    fn open(bus: &Bus, setup: &Setup, opts: &Options) -> anyhow::Result<Self> {
        let (spec, arm_names) = dataset_spec(setup)?;
        let r = setup.recorder.clone();
        let video = VideoSettings { preset: r.preset.clone(), crf: r.crf, ..VideoSettings::default() };
        foresight_data::video::preload()?;
        let writer = DatasetWriter::open(&opts.dir, spec.clone(), video)?;
        let already = writer.totals().episodes;
        let streams = setup.cameras();
        let mut cameras = Vec::new();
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
        let control = bus.subscriber::<RecorderControl>(topic::RECORDER_CONTROL)?;
        let status_out = bus.publisher(topic::RECORDER_STATUS)?;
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
            discard_camera_loss: r.camera_loss == CameraLoss::Discard,
        };
        let sim = match &setup.sim {
            Some(_) => Some(SimEpisodes::new(bus, setup.control_hz)?),
            None => None,
        };
        // A simulated task names itself unless the setup says otherwise.
        let task = match &setup.sim {
            Some(s) if r.task == RecorderSpec::default().task => s.task.description().to_string(),
            _ => r.task.clone(),
        };
        Ok(Self {
            phases: EpisodePhases::new(plan, saved_before, now_ns()),
            writer: Arc::new(Mutex::new(writer)),
            episode: None,
            saving: None,
            last_save_s: 0.0,
            ticker: Ticker::new(spec.fps as f64),
            pending: PendingRows::new(spec.fps as f64),
            last_status: Instant::now() - Duration::from_secs(1),
            failed: None,
            sim,
            sim_rows: SimRows::new(arms.len(), cameras.len()),
            task,
            cameras,
            arms,
            control,
            status_out,
            wake,
            spec,
            episode_ns: (r.episode_s * 1e9) as u64,
        })
    }

    /// A save that finished: count it, or keep its error.
    fn collect_finished_save(&mut self) {
        if !self.saving.as_ref().is_some_and(|h| h.is_finished()) {
            return;
        }
        match self.saving.take().expect("checked").join().expect("save thread") {
            Ok(s) => {
                self.phases.saved();
                self.last_save_s = s.save_s as f32;
                log_saved(&s);
            }
            Err(e) => self.failed = Some(format!("{e:#}")),
        }
    }

    /// The episode in progress goes; what was saved stays as it was. The
    /// node stays up (reporting FAILED) until the run ends.
    fn fail(mut self, e: &str) -> anyhow::Result<()> {
        if let Some(ep) = self.episode.take() {
            self.writer.lock().expect("writer").abandon(*ep);
        }
        if let Some(h) = self.saving.take() {
            if h.join().expect("save thread").is_ok() {
                self.phases.saved();
            }
        }
        let saved = self.phases.saved_count();
        tracing::error!(
            "recording stopped: {e}; the episode in progress is dropped, the {saved} saved before are intact"
        );
        publish_status(&mut self.status_out, recorder_state::FAILED, 0, 0, saved, 0.0, self.last_save_s)?;
        while !signals::stop_requested() {
            std::thread::sleep(Duration::from_millis(50));
        }
        bail!("recording failed: {e}");
    }

    /// One pass: commands in, rows into the episode, the phases' next step, the status out.
    fn step(&mut self) -> anyhow::Result<()> {
        let mut inputs = Inputs::default();
        while let Some(c) = self.control.try_recv()? {
            if c.command == recorder_command::SET_TASK {
                self.task = c.task_text().to_string();
                tracing::info!("task from the next episode on: {}", self.task);
            } else {
                inputs.command = Command::from_code(c.command).or(inputs.command);
            }
        }
        if !self.read(&mut inputs)? {
            return Ok(());
        }
        match self.phases.tick(now_ns(), &inputs) {
            Step::Wait | Step::Finish => {}
            Step::Begin => self.begin()?,
            Step::Discard(why) => self.discard(why)?,
            Step::Save => self.save()?,
        }
        if self.last_status.elapsed() >= Duration::from_millis(100) {
            self.last_status = Instant::now();
            let (state, remaining) = self.phases.status(now_ns());
            let (episode, frames) = self.episode.as_ref().map_or((0, 0), |e| (e.index, e.len()));
            let saved = self.phases.saved_count();
            publish_status(&mut self.status_out, state, episode, frames, saved, remaining, self.last_save_s)?;
        }
        Ok(())
    }

    /// The bus into the episode (recording) or the latest values (between
    /// episodes), and what the phases need to know of it. False when the
    /// dataset failed (`self.failed`).
    fn read(&mut self, inputs: &mut Inputs) -> anyhow::Result<bool> {
        let (cameras, arms) = (&mut self.cameras, &mut self.arms);
        match (self.phases.phase(), self.episode.as_mut()) {
            (Phase::Recording { since_ns }, Some(e)) => {
                let recorded = match self.sim.as_mut() {
                    Some(s) => record_sim_steps(s, e, &mut self.sim_rows, cameras, arms, &self.wake)?,
                    None => {
                        let rows = if cameras.is_empty() {
                            self.ticker.wait();
                            drain(cameras, arms)?;
                            vec![(now_ns(), None)]
                        } else {
                            self.wake.wait(Duration::from_millis(5));
                            poll_rows(cameras, arms, &mut self.pending)?
                        };
                        let end_ns = since_ns + self.episode_ns;
                        record_rows(e, rows, since_ns, end_ns, cameras, arms)?
                    }
                };
                match recorded {
                    Ok(over) => inputs.episode_over = over,
                    Err(err) => {
                        self.failed = Some(format!("{err:#}"));
                        return Ok(false);
                    }
                }
                inputs.episode_empty = e.is_empty();
                inputs.camera_lost = e.stale_camera_frames() > 0;
            }
            (Phase::Resetting { .. }, _) => {
                self.wake.wait(Duration::from_millis(10));
                match self.sim.as_mut() {
                    Some(s) => {
                        // The next episode's first step must still be queued when it begins.
                        feed(&mut self.sim_rows, cameras, arms)?;
                        inputs.sim_episode_began = s.next_episode_began()?;
                    }
                    None => drain(cameras, arms)?,
                }
            }
            _ => {
                self.wake.wait(Duration::from_millis(10));
                drain(cameras, arms)?;
            }
        }
        Ok(true)
    }

    fn begin(&mut self) -> anyhow::Result<()> {
        self.sim_rows.reset();
        let e = self.writer.lock().expect("writer").begin(&self.task)?;
        tracing::info!("recording episode {} ({})", e.index, self.task);
        self.episode = Some(Box::new(e));
        Ok(())
    }

    fn discard(&mut self, why: DiscardReason) -> anyhow::Result<()> {
        let e = self.episode.take().context("an episode to discard")?;
        match why {
            DiscardReason::Asked => tracing::info!("episode {} discarded", e.index),
            DiscardReason::CameraLost => tracing::warn!(
                "episode {} discarded: a camera stopped delivering during it ({} rows with a stale frame; [recorder] camera_loss = \"discard\")",
                e.index,
                e.stale_camera_frames()
            ),
            _ => tracing::info!("episode {} stopped before its first frame: discarded", e.index),
        }
        self.writer.lock().expect("writer").discard(*e)?;
        Ok(())
    }

    /// Saves on a thread, so the next episode records while the last one's files are finished.
    fn save(&mut self) -> anyhow::Result<()> {
        let e = self.episode.take().context("an episode to save")?;
        if let Some(prev) = self.saving.take() {
            // Saves go in order; the previous one is long done by now.
            match prev.join().expect("save thread") {
                Ok(_) => self.phases.saved(),
                Err(err) => {
                    // This episode goes with the failure, as one in progress would.
                    self.episode = Some(e);
                    self.failed = Some(format!("{err:#}"));
                    return Ok(());
                }
            }
        }
        tracing::info!("episode {} stopped after {} frames; saving", e.index, e.len());
        let w = self.writer.clone();
        self.saving = Some(std::thread::spawn(move || {
            let finished = e.finish()?;
            Ok(w.lock().expect("writer").commit(finished)?)
        }));
        Ok(())
    }

    /// Stopping: an episode in progress is saved if it has a second of data.
    fn finish(mut self) -> anyhow::Result<()> {
        if let Some(e) = self.episode.take() {
            match self.phases.stop(e.duration_s()) {
                Some(Step::Save) => {
                    tracing::info!("run stopping: saving the episode in progress ({} frames)", e.len());
                    let finished = e.finish()?;
                    self.writer.lock().expect("writer").commit(finished)?;
                    self.phases.saved();
                }
                _ => self.writer.lock().expect("writer").discard(*e)?,
            }
        }
        if let Some(prev) = self.saving.take() {
            prev.join().expect("save thread")?;
            self.phases.saved();
        }
        let saved = self.phases.saved_count();
        publish_status(&mut self.status_out, recorder_state::DONE, 0, 0, saved, 0.0, self.last_save_s)?;
        let drops: Vec<String> = self
            .spec
            .cameras
            .iter()
            .zip(&self.cameras)
            .map(|(c, s)| format!("{} {}", c.name, s.frames.stats().drops()))
            .collect();
        tracing::info!(
            "recorder stopped: {saved} episodes saved in this run; frames it missed per camera: {}{}",
            drops.join(", "),
            match self.sim.is_some() {
                true => format!("; sim steps recorded without their own frame: {}", self.sim_rows.missed_frames),
                false => String::new(),
            }
        );
        Ok(())
    }
}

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
