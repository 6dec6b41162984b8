//! The policy node: camera frames and follower states in, action chunks out.
//! In policy mode it executes the chunks at the control rate (open loop or
//! temporally ensembled); when to ask, imagine and send is decided by
//! [`ChunkScheduler`], this file moves what it decides. The arm nodes' safety gates
//! still clamp, limit the step and hold the arm when commands stop.
//! Inference runs on its own thread. On the wall clock it starts before the
//! current chunk runs out, so the next is ready in time; against a lockstep
//! sim it runs when the chunk has run out, and the sim waits for it.
//! Imagined chunks (actions and the future frames) are the executed ones in
//! policy mode; in teleop they are only shown. A sim's new episode starts
//! the policy afresh.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context};
use candle_core::Device;
use foresight_core::policy::{Policy, PolicyConfig};
use foresight_core::tokenizer::imagine::check_compatible;
use foresight_core::tokenizer::VideoTokenizer;
use foresight_drivers::sim::EPISODE_STEPS;
use foresight_runtime::bus::{topic, Bus, Publisher, SlicePublisher, SliceSubscriber, Subscriber, WakeListener};
use foresight_runtime::chunk_scheduler::{Answered, ChunkScheduler, SchedulerSettings};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{
    ActionChunk, ArmCommand, ArmState, ControlMode, FrameHeader, ImaginedHeader, PixelFormat, SimStatus,
};
use foresight_runtime::setup::{PolicySpec, Setup};
use foresight_runtime::stats;
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::signals;

mod inference;
mod observation;
mod reality;
mod step_sync;
use inference::{Answer, Done, Inference, Job, Ticket};
use observation::{observe, to_policy_rgb, to_video_size};
use reality::{publish_frames, Reality};
use step_sync::StepSync;

/// `given` (`foresight run --policy DIR`), else the setup's `[policy] checkpoint`.
fn checkpoint_dir(setup: &Setup, given: Option<&Path>) -> anyhow::Result<PathBuf> {
    match given {
        Some(dir) => Ok(dir.to_path_buf()),
        None => setup.policy_checkpoint().context("the setup has no [policy] and there is no --policy"),
    }
}

/// The best device this build can use.
pub fn device() -> Device {
    #[cfg(feature = "cuda")]
    if let Ok(d) = Device::new_cuda(0) {
        return d;
    }
    Device::Cpu
}

/// The tokenizer for imagined frames: `given` (`foresight run --tokenizer DIR`), else the setup's.
fn tokenizer_dir(setup: &Setup, given: Option<&Path>) -> Option<PathBuf> {
    given.map(Path::to_path_buf).or_else(|| setup.policy_tokenizer())
}

struct Arm {
    joints: usize,
    states: Subscriber<ArmState>,
    commands: Publisher<ArmCommand>,
    latest: Option<ArmState>,
}

pub fn run(bus: &Bus, setup: &Setup, checkpoint: Option<&Path>, tokenizer: Option<&Path>) -> anyhow::Result<()> {
    let mut node = PolicyNode::open(bus, setup, checkpoint, tokenizer)?;
    while !signals::stop_requested() {
        let now = node.wait();
        node.step(now)?;
    }
    node.finish();
    Ok(())
}

/// What the node holds between ticks.
struct PolicyNode {
    config: PolicyConfig,
    /// A lockstep sim takes one step per command and waits while the policy thinks.
    lockstep: bool,
    period_ns: u64,
    /// Between two imagined frames.
    stride_ns: u64,
    cameras: Vec<SliceSubscriber<FrameHeader>>,
    /// The latest frame of each camera, at the policy's size, and its time.
    frames: Vec<Option<Vec<u8>>>,
    frame_times: Vec<u64>,
    /// Which of `cameras` the video tokens come from.
    video_index: usize,
    arms: Vec<Arm>,
    mode_in: Subscriber<ControlMode>,
    /// A sim's status says which episode the observations belong to.
    sim_status: Option<Subscriber<SimStatus>>,
    /// Against a lockstep sim: a chunk is asked on the step's own frames and states.
    step_sync: StepSync,
    chunks_out: Publisher<ActionChunk>,
    /// Decoded imagined frames, when there is a tokenizer.
    imagined_out: Option<SlicePublisher<ImaginedHeader>>,
    /// What then really happened, and how the imagination compares.
    reality: Option<Reality>,
    inference: Inference,
    scheduler: ChunkScheduler,
    ticker: Ticker,
    wake: WakeListener,
    latency_ms: Vec<f64>,
    /// Noise comes from a seed: the episode's in a sim, so an evaluation replays exactly.
    rng: StdRng,
    /// Chunks only shown (teleop, hold) draw from their own stream: when one
    /// is asked for beside an episode's start depends on timing, and it must
    /// not shift the executed chunks' noise.
    shown_rng: StdRng,
}

impl PolicyNode {
    fn open(bus: &Bus, setup: &Setup, checkpoint: Option<&Path>, tokenizer: Option<&Path>) -> anyhow::Result<Self> {
        let dir = checkpoint_dir(setup, checkpoint)?;
        let device = device();
        // The node reads the setup file; `--policy DIR` alone leaves it without [policy].
        let spec = setup.policy.clone().unwrap_or_else(|| PolicySpec::new(dir.clone()));
        let policy = load_policy(&dir, &spec, &device)?;
        let config = policy.config.clone();
        let cameras = subscribe_cameras(bus, setup, &config, &dir)?;
        let arms = follower_arms(bus, setup, &config, &dir)?;
        let mode_in = bus.subscriber(topic::CONTROL_MODE)?;
        let chunks_out = bus.publisher(topic::POLICY_CHUNK)?;
        let sim_status = match setup.sim {
            Some(_) => Some(bus.subscriber(topic::SIM_STATUS)?),
            None => None,
        };
        let tokenizer = load_tokenizer(tokenizer_dir(setup, tokenizer), &config, &device)?;
        let video_index = config.cameras.iter().position(|c| *c == config.video_camera).unwrap_or(0);
        let (video_h, video_w) = config.video_size();
        let imagined_len = 4 * config.latent_frames() * video_h * video_w * 3;
        let period_ns = (1e9 / setup.control_hz) as u64;
        let stride_ns = config.video.frame_stride as u64 * period_ns;
        let (imagined_out, reality) = match tokenizer.is_some() {
            true => (
                Some(bus.slice_publisher(topic::POLICY_IMAGINATION, imagined_len)?),
                Some(Reality::new(bus, imagined_len, &config, period_ns, stride_ns)?),
            ),
            false => (None, None),
        };
        let inference = Inference::spawn(policy, tokenizer)?;
        let lockstep = setup.sim.as_ref().is_some_and(|s| !s.realtime);
        // Each step stamped on every input: the sim renders every step, and the policy sees its camera only.
        let stamps_every_step = setup.sim.as_ref().and_then(|s| s.camera.as_ref()).is_some_and(|c| {
            c.every == 1 && config.cameras.iter().all(|name| name.as_str() == c.name.get_ref().as_str())
        });
        let scheduler = ChunkScheduler::new(
            SchedulerSettings {
                lockstep,
                sim: sim_status.is_some(),
                episode_steps: EPISODE_STEPS,
                control_hz: setup.control_hz,
                chunk: config.chunk,
                execution: spec.execution(),
                imagine_hz: spec.imagine_hz,
                prefetch_actions: spec.prefetch_actions,
            },
            now_ns(),
        );
        tracing::info!(
            "policy {} ({}, chunk {}, {} camera(s) at {}×{}) on {:?}; {}",
            dir.display(),
            config.preset,
            config.chunk,
            config.cameras.len(),
            config.image_height,
            config.image_width,
            device,
            scheduler.execution().describe()
        );
        Ok(Self {
            lockstep,
            period_ns,
            stride_ns,
            frames: vec![None; cameras.len()],
            frame_times: vec![0; cameras.len()],
            cameras,
            video_index,
            arms,
            mode_in,
            sim_status,
            step_sync: StepSync::new(lockstep && stamps_every_step),
            chunks_out,
            imagined_out,
            reality,
            inference,
            scheduler,
            ticker: Ticker::new(setup.control_hz),
            wake: bus.wake_listener()?,
            latency_ms: Vec::new(),
            rng: StdRng::seed_from_u64(now_ns()),
            shown_rng: StdRng::seed_from_u64(now_ns() ^ 0x5eed),
            config,
        })
    }

    /// Until the next tick: the control period, or against a lockstep sim its next step.
    fn wait(&mut self) -> u64 {
        if self.lockstep {
            self.wake.wait(Duration::from_nanos(self.period_ns));
            now_ns()
        } else {
            self.ticker.wait()
        }
    }

    fn step(&mut self, now: u64) -> anyhow::Result<()> {
        while let Some(m) = self.mode_in.try_recv()? {
            self.scheduler.set_mode(m.mode);
        }
        // Read before the states: the sim publishes a step's states, then its status.
        self.read_sim_status()?;
        let sim_step = self.scheduler.sim_step();
        self.read_cameras(sim_step)?;
        for a in &mut self.arms {
            if let Some(s) = a.states.latest()? {
                a.latest = Some(s);
            }
        }
        while let Ok(done) = self.inference.answers.try_recv() {
            match done? {
                Done::Inferred(answer) => self.answered(answer)?,
                Done::Reconstructed { id, frames } => {
                    if let Some(r) = self.reality.as_mut() {
                        r.reconstructed(id, &frames)?;
                    }
                }
            }
        }

        let observed = self.frames.iter().all(|f| f.is_some())
            && self.arms.iter().all(|a| a.latest.is_some())
            && self.step_sync.ready(
                self.frame_times
                    .iter()
                    .copied()
                    .chain(self.arms.iter().flat_map(|a| a.latest.map(|s| s.header.timestamp_ns))),
                std::time::Instant::now(),
            );
        let tick = self.scheduler.tick(now, observed);
        if let Some(plan) = tick.ask {
            let watch_t = if self.lockstep { sim_step * self.period_ns } else { self.frame_times[self.video_index] };
            let ticket = Ticket { plan, observation_ns: now_ns(), watch_t };
            let noise = if plan.execute { &mut self.rng } else { &mut self.shown_rng };
            let decoding = self.imagined_out.is_some();
            let request = observe(&self.config, &self.frames, &self.arms, decoding, self.video_index, noise, ticket);
            self.inference.jobs.send(Job::Infer(request)).context("the inference thread ended")?;
        }
        if let Some(action) = tick.command {
            let mut offset = 0;
            for a in &mut self.arms {
                let mut cmd = ArmCommand::position_target(&action[offset..offset + a.joints]);
                cmd.header.timestamp_ns = now;
                a.commands.publish(cmd)?;
                offset += a.joints;
            }
        }
        Ok(())
    }

    /// A new episode starts the policy afresh (and, in lockstep, its noise from the episode's seed).
    fn read_sim_status(&mut self) -> anyhow::Result<()> {
        let Some(sub) = self.sim_status.as_mut() else { return Ok(()) };
        while let Some(st) = sub.try_recv()? {
            self.step_sync.status(st.header.timestamp_ns);
            if let Some(new) = self.scheduler.sim_status(st.episode, st.seed, st.step) {
                if let Some(r) = self.reality.as_mut() {
                    r.clear();
                }
                if self.lockstep {
                    self.rng = StdRng::seed_from_u64(u64::from(new.seed));
                }
                tracing::debug!("episode {} (seed {}): policy starts afresh", new.episode, new.seed);
            }
        }
        Ok(())
    }

    /// Each camera's latest frame at the policy's size; the video camera's also to reality.
    fn read_cameras(&mut self, sim_step: u64) -> anyhow::Result<()> {
        let (h, w) = (self.config.image_height, self.config.image_width);
        for (i, cam) in self.cameras.iter_mut().enumerate() {
            let Some(sample) = cam.latest()? else { continue };
            let header = sample.header();
            if header.format != PixelFormat::Rgb8 {
                bail!("the policy needs RGB frames; a camera sends {:?}", header.format);
            }
            let rgb = to_policy_rgb(sample.bytes(), header, h, w);
            if let (true, Some(r)) = (i == self.video_index, self.reality.as_mut()) {
                let t = if self.lockstep { sim_step * self.period_ns } else { header.header.timestamp_ns };
                r.frame(t, &to_video_size(&self.config, &rgb), &self.inference.jobs)?;
            }
            self.frames[i] = Some(rgb);
            self.frame_times[i] = header.header.timestamp_ns;
        }
        Ok(())
    }

    /// A chunk back from the inference thread: to the scheduler, the bus and reality.
    fn answered(&mut self, mut answer: Answer) -> anyhow::Result<()> {
        let t = answer.ticket;
        let verdict = self.scheduler.answered(&t.plan, answer.took, &answer.actions);
        if verdict == Answered::Stale {
            tracing::debug!("dropped a chunk of the last episode");
            return Ok(());
        }
        if let (Some(out), Some(imagined)) = (self.imagined_out.as_mut(), answer.imagined.as_ref()) {
            let (h, w) = self.config.video_size();
            let refs: Vec<&[u8]> = imagined.iter().map(|f| f.as_slice()).collect();
            publish_frames(out, &refs, t.observation_ns, self.stride_ns, h, w)?;
            if let (Some(r), Some(observed)) = (self.reality.as_mut(), answer.observed.take()) {
                r.imagined(t.watch_t, t.observation_ns, observed, imagined.clone(), &self.inference.jobs)?;
            }
        }
        self.latency_ms.push(answer.took.as_secs_f64() * 1e3);
        publish_chunk(&mut self.chunks_out, &answer, self.period_ns, verdict == Answered::Executed)
    }

    fn finish(mut self) {
        self.inference.finish();
        self.latency_ms.sort_by(f64::total_cmp);
        tracing::info!(
            "policy: {} chunks, inference p50 {:.0} ms, p90 {:.0} ms; ran out of actions {} time(s){}",
            self.latency_ms.len(),
            stats::percentile(&self.latency_ms, 0.5),
            stats::percentile(&self.latency_ms, 0.9),
            self.scheduler.ran_out(),
            match (self.lockstep, self.step_sync.late) {
                (false, _) => String::new(),
                (true, 0) => " (lockstep: the sim waited)".into(),
                (true, n) => format!(" (lockstep: the sim waited; {n} step(s) whose frame or states came late)"),
            }
        );
    }
}

fn load_policy(dir: &Path, spec: &PolicySpec, device: &Device) -> anyhow::Result<Policy> {
    let precision = spec
        .precision
        .as_deref()
        .map(str::parse)
        .transpose()
        .map_err(|e: String| anyhow::anyhow!("policy.precision: {e}"))?;
    let policy =
        Policy::load_in(dir, device, precision).with_context(|| format!("policy checkpoint {}", dir.display()))?;
    tracing::info!("policy: decoder products in {}", policy.model.precision.name());
    Ok(policy)
}

/// The cameras the policy sees, in its order; each must be in the setup.
fn subscribe_cameras(
    bus: &Bus,
    setup: &Setup,
    config: &PolicyConfig,
    dir: &Path,
) -> anyhow::Result<Vec<SliceSubscriber<FrameHeader>>> {
    let known: Vec<String> = setup.cameras().into_iter().map(|c| c.name).collect();
    let mut cameras = Vec::new();
    for name in &config.cameras {
        if !known.contains(name) {
            bail!(
                "{}: the policy sees camera `{name}`, which the setup does not have ({})",
                dir.display(),
                known.join(", ")
            );
        }
        cameras.push(bus.slice_subscriber(&topic::camera_frame(name))?);
    }
    Ok(cameras)
}

/// The setup's followers, whose joints together must be the policy's state and action.
fn follower_arms(bus: &Bus, setup: &Setup, config: &PolicyConfig, dir: &Path) -> anyhow::Result<Vec<Arm>> {
    let mut arms = Vec::new();
    for f in setup.followers() {
        arms.push(Arm {
            joints: f.lower.len(),
            states: bus.subscriber(&topic::arm_state(&f.name))?,
            commands: bus.publisher(&topic::arm_command(&f.name))?,
            latest: None,
        });
    }
    let joints: usize = arms.iter().map(|a| a.joints).sum();
    if joints != config.state_dim || joints != config.action_dim {
        bail!(
            "{}: the policy has state_dim {} and action_dim {}, the setup's followers have {joints} joints in all",
            dir.display(),
            config.state_dim,
            config.action_dim
        );
    }
    Ok(arms)
}

fn load_tokenizer(
    dir: Option<PathBuf>,
    config: &PolicyConfig,
    device: &Device,
) -> anyhow::Result<Option<VideoTokenizer>> {
    let Some(t) = dir else {
        tracing::info!("no tokenizer: imagined video codes are not decoded into frames");
        return Ok(None);
    };
    let tok =
        foresight_core::tokenizer::load(&t, device).with_context(|| format!("policy tokenizer {}", t.display()))?;
    check_compatible(&tok, config).map_err(|e| anyhow::anyhow!("{}: {e}", t.display()))?;
    tracing::info!("imagined frames decoded by tokenizer {} ({})", t.display(), tok.config.preset);
    Ok(Some(tok))
}

fn publish_chunk(
    out: &mut Publisher<ActionChunk>,
    answer: &Answer,
    period_ns: u64,
    executing: bool,
) -> anyhow::Result<()> {
    let mut chunk = ActionChunk {
        observation_ns: answer.ticket.observation_ns,
        period_ns,
        executing: executing as u32,
        horizon: answer.actions.len().min(foresight_runtime::msg::MAX_HORIZON) as u32,
        action_dim: answer.actions.first().map_or(0, |a| a.len()) as u32,
        ..Default::default()
    };
    chunk.header.timestamp_ns = answer.ticket.observation_ns;
    for (row, action) in chunk.actions.iter_mut().zip(&answer.actions) {
        for (slot, v) in row.iter_mut().zip(action) {
            *slot = *v;
        }
    }
    out.publish(chunk)?;
    Ok(())
}
