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

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context};
use candle_core::Device;
use foresight_core::policy::preprocess::{resize_rgb, shifted_chw};
use foresight_core::policy::{AttentionMask, Policy, PolicyConfig};
use foresight_core::seeded;
use foresight_core::tokenizer::imagine::check_compatible;
use foresight_drivers::sim::EPISODE_STEPS;
use foresight_runtime::bus::{topic, Bus, Publisher, SlicePublisher, SliceSubscriber, Subscriber};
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
mod reality;
use inference::{Answer, Done, Inference, Job, Request, Ticket};
use reality::{publish_frames, Reality};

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
    let dir = checkpoint_dir(setup, checkpoint)?;
    let device = device();
    // The node reads the setup file; `--policy DIR` alone leaves it without [policy].
    let spec = setup.policy.clone().unwrap_or_else(|| PolicySpec::new(dir.clone()));
    let precision = spec
        .precision
        .as_deref()
        .map(str::parse)
        .transpose()
        .map_err(|e: String| anyhow::anyhow!("policy.precision: {e}"))?;
    let policy =
        Policy::load_in(&dir, &device, precision).with_context(|| format!("policy checkpoint {}", dir.display()))?;
    tracing::info!("policy: decoder products in {}", policy.model.precision.name());
    let config = policy.config.clone();

    let mut cameras: Vec<SliceSubscriber<FrameHeader>> = Vec::new();
    let known: Vec<String> = setup.cameras().into_iter().map(|c| c.name).collect();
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
    let mut mode_in: Subscriber<ControlMode> = bus.subscriber(topic::CONTROL_MODE)?;
    let mut chunks_out: Publisher<ActionChunk> = bus.publisher(topic::POLICY_CHUNK)?;
    // A sim's status says which episode the observations belong to.
    let mut sim_status: Option<Subscriber<SimStatus>> = match setup.sim {
        Some(_) => Some(bus.subscriber(topic::SIM_STATUS)?),
        None => None,
    };
    let tokenizer = match tokenizer_dir(setup, tokenizer) {
        Some(t) => {
            let tok = foresight_core::tokenizer::load(&t, &device)
                .with_context(|| format!("policy tokenizer {}", t.display()))?;
            check_compatible(&tok, &config).map_err(|e| anyhow::anyhow!("{}: {e}", t.display()))?;
            tracing::info!("imagined frames decoded by tokenizer {} ({})", t.display(), tok.config.preset);
            Some(tok)
        }
        None => {
            tracing::info!("no tokenizer: imagined video codes are not decoded into frames");
            None
        }
    };
    let video_index = config.cameras.iter().position(|c| *c == config.video_camera).unwrap_or(0);
    let (video_h, video_w) = config.video_size();
    let imagined_len = 4 * config.latent_frames() * video_h * video_w * 3;
    let mut imagined_out: Option<SlicePublisher<ImaginedHeader>> = match tokenizer.is_some() {
        true => Some(bus.slice_publisher(topic::POLICY_IMAGINATION, imagined_len)?),
        false => None,
    };
    let period_ns = (1e9 / setup.control_hz) as u64;
    let stride_ns = config.video.frame_stride as u64 * period_ns;
    // What then really happened, and how the imagination compares.
    let mut reality = match tokenizer.is_some() {
        true => Some(Reality::new(bus, imagined_len, &config, period_ns, stride_ns)?),
        false => None,
    };

    let inference = Inference::spawn(policy, tokenizer)?;
    // A lockstep sim takes one step per command and waits while the policy thinks.
    let lockstep = setup.sim.as_ref().is_some_and(|s| !s.realtime);
    let mut scheduler = ChunkScheduler::new(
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

    let mut ticker = Ticker::new(setup.control_hz);
    let wake = bus.wake_listener()?;
    let mut frames: Vec<Option<Vec<u8>>> = vec![None; cameras.len()];
    let mut frame_times: Vec<u64> = vec![0; cameras.len()];
    let mut latency_ms: Vec<f64> = Vec::new();
    // Noise comes from a seed: the episode's in a sim, so an evaluation replays exactly.
    // Chunks only shown (teleop, hold) draw from their own stream: when one
    // is asked for beside an episode's start depends on timing, and it must
    // not shift the executed chunks' noise.
    let mut rng = StdRng::seed_from_u64(now_ns());
    let mut shown_rng = StdRng::seed_from_u64(now_ns() ^ 0x5eed);

    while !signals::stop_requested() {
        let now = if lockstep {
            wake.wait(Duration::from_nanos(period_ns));
            now_ns()
        } else {
            ticker.wait()
        };
        while let Some(m) = mode_in.try_recv()? {
            scheduler.set_mode(m.mode);
        }
        // Read before the states: the sim publishes a step's states, then its status.
        if let Some(sub) = sim_status.as_mut() {
            while let Some(st) = sub.try_recv()? {
                if let Some(new) = scheduler.sim_status(st.episode, st.seed, st.step) {
                    if let Some(r) = reality.as_mut() {
                        r.clear();
                    }
                    if lockstep {
                        rng = StdRng::seed_from_u64(u64::from(new.seed));
                    }
                    tracing::debug!("episode {} (seed {}): policy starts afresh", new.episode, new.seed);
                }
            }
        }
        let sim_step = scheduler.sim_step();
        for (i, (cam, slot)) in cameras.iter_mut().zip(frames.iter_mut()).enumerate() {
            if let Some(sample) = cam.latest()? {
                let h = sample.header();
                if h.format != PixelFormat::Rgb8 {
                    bail!("the policy needs RGB frames; a camera sends {:?}", h.format);
                }
                let rgb = to_policy_rgb(sample.bytes(), h, config.image_height, config.image_width);
                if let (true, Some(r)) = (i == video_index, reality.as_mut()) {
                    let t = if lockstep { sim_step * period_ns } else { h.header.timestamp_ns };
                    r.frame(t, &to_video_size(&config, &rgb), &inference.jobs)?;
                }
                *slot = Some(rgb);
                frame_times[i] = h.header.timestamp_ns;
            }
        }
        for a in &mut arms {
            if let Some(s) = a.states.latest()? {
                a.latest = Some(s);
            }
        }
        while let Ok(done) = inference.answers.try_recv() {
            let mut answer = match done? {
                Done::Inferred(a) => a,
                Done::Reconstructed { id, frames } => {
                    if let Some(r) = reality.as_mut() {
                        r.reconstructed(id, &frames)?;
                    }
                    continue;
                }
            };
            let t = answer.ticket;
            let verdict = scheduler.answered(&t.plan, answer.took, &answer.actions);
            if verdict == Answered::Stale {
                tracing::debug!("dropped a chunk of the last episode");
                continue;
            }
            if let (Some(out), Some(imagined)) = (imagined_out.as_mut(), answer.imagined.as_ref()) {
                let refs: Vec<&[u8]> = imagined.iter().map(|f| f.as_slice()).collect();
                publish_frames(out, &refs, t.observation_ns, stride_ns, video_h, video_w)?;
                if let (Some(r), Some(observed)) = (reality.as_mut(), answer.observed.take()) {
                    r.imagined(t.watch_t, t.observation_ns, observed, imagined.clone(), &inference.jobs)?;
                }
            }
            latency_ms.push(answer.took.as_secs_f64() * 1e3);
            publish_chunk(&mut chunks_out, &answer, period_ns, verdict == Answered::Executed)?;
        }

        let observed = frames.iter().all(|f| f.is_some()) && arms.iter().all(|a| a.latest.is_some());
        let tick = scheduler.tick(now, observed);
        if let Some(plan) = tick.ask {
            let watch_t = if lockstep { sim_step * period_ns } else { frame_times[video_index] };
            let ticket = Ticket { plan, observation_ns: now_ns(), watch_t };
            let noise = if plan.execute { &mut rng } else { &mut shown_rng };
            let request = observe(&config, &frames, &arms, imagined_out.is_some(), video_index, noise, ticket);
            inference.jobs.send(Job::Infer(request)).context("the inference thread ended")?;
        }
        if let Some(action) = tick.command {
            let mut offset = 0;
            for a in &mut arms {
                let mut cmd = ArmCommand::position_target(&action[offset..offset + a.joints]);
                cmd.header.timestamp_ns = now;
                a.commands.publish(cmd)?;
                offset += a.joints;
            }
        }
    }
    inference.finish();
    latency_ms.sort_by(f64::total_cmp);
    tracing::info!(
        "policy: {} chunks, inference p50 {:.0} ms, p90 {:.0} ms; ran out of actions {} time(s){}",
        latency_ms.len(),
        stats::percentile(&latency_ms, 0.5),
        stats::percentile(&latency_ms, 0.9),
        scheduler.ran_out(),
        if lockstep { " (lockstep: the sim waited)" } else { "" }
    );
    Ok(())
}

/// The request for the observation now: the frames as the policy's input,
/// the followers' positions, and the noise the sampler starts from.
fn observe(
    config: &PolicyConfig,
    frames: &[Option<Vec<u8>>],
    arms: &[Arm],
    decoding: bool,
    video_index: usize,
    rng: &mut StdRng,
    ticket: Ticket,
) -> Request {
    let (h, w) = (config.image_height, config.image_width);
    let mut images = Vec::with_capacity(frames.len() * 3 * h * w);
    for f in frames.iter().flatten() {
        shifted_chw(f, h, w, 0, 0, &mut images);
    }
    let qpos = arms.iter().flat_map(|a| a.latest.expect("observed").positions().to_vec()).collect();
    let action_noise = seeded::normal(rng, config.chunk * config.action_dim, 0.0, 1.0);
    let with_tokens = ticket.plan.imagine || policy_needs_video(config);
    let token_noise = with_tokens.then(|| seeded::normal(rng, config.video_tokens() * config.token_dim(), 0.0, 1.0));
    // The frame the decoded future starts from, when there is one.
    let video_frame = match decoding && with_tokens {
        true => frames.get(video_index).and_then(|f| f.as_ref()).map(|f| to_video_size(config, f).into_owned()),
        false => None,
    };
    Request { images, qpos, video_frame, action_noise, token_noise, ticket }
}

/// Full attention lets the actions see the video tokens: every chunk denoises both.
fn policy_needs_video(c: &PolicyConfig) -> bool {
    c.attention == AttentionMask::Full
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

/// An observation-sized frame at the video tokens' size (borrowed when they are the same).
fn to_video_size<'a>(config: &PolicyConfig, rgb: &'a [u8]) -> Cow<'a, [u8]> {
    let (h, w) = config.video_size();
    match (h, w) == (config.image_height, config.image_width) {
        true => Cow::Borrowed(rgb),
        false => Cow::Owned(resize_rgb(rgb, config.image_height, config.image_width, h, w)),
    }
}

/// A camera frame (rows `stride` bytes apart) as packed RGB at the policy's size.
fn to_policy_rgb(bytes: &[u8], h: &FrameHeader, to_h: usize, to_w: usize) -> Vec<u8> {
    let (w, rows, stride) = (h.width as usize, h.height as usize, h.stride as usize);
    let mut packed = Vec::with_capacity(w * rows * 3);
    for y in 0..rows {
        packed.extend_from_slice(&bytes[y * stride..y * stride + w * 3]);
    }
    resize_rgb(&packed, rows, w, to_h, to_w)
}
