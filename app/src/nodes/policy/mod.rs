//! The policy node: camera frames and follower states in, action chunks out.
//! In policy mode it executes the chunks at the control rate (open loop or
//! temporally ensembled, [`ActionSchedule`]); the arm nodes' safety gates
//! still clamp, limit the step and hold the arm when commands stop.
//! Inference runs on its own thread. On the wall clock it starts before the
//! current chunk runs out, so the next is ready in time; against a lockstep
//! sim it runs when the chunk has run out, and the sim waits for it.
//! Imagined chunks (actions and the future frames) are the executed ones in
//! policy mode; in teleop they are only shown. A sim's new episode starts
//! the policy afresh.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use foresight_core::policy::preprocess::{resize_rgb, shifted_chw};
use foresight_core::policy::{Noise, Observation, Policy};
use foresight_core::seeded;
use foresight_core::tokenizer::imagine::{check_compatible, current_codes, imagined_frames};
use foresight_core::tokenizer::patching::tensor_to_frames;
use foresight_core::tokenizer::VideoTokenizer;
use foresight_drivers::sim::EPISODE_STEPS;
use foresight_runtime::bus::{topic, Bus, Publisher, SlicePublisher, SliceSubscriber, Subscriber};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::execution::ActionSchedule;
use foresight_runtime::msg::{
    ActionChunk, ArmCommand, ArmState, ControlMode, FrameHeader, ImaginedHeader, Mode, PixelFormat, SimStatus,
};
use foresight_runtime::setup::{PolicySpec, Setup};
use foresight_runtime::stats;
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::signals;

mod reality;
use reality::{publish_frames, reconstruct, Reality};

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

struct Request {
    images: Vec<f32>,
    qpos: Vec<f32>,
    /// The video camera's frame at the policy's size, when imagining.
    video_frame: Option<Vec<u8>>,
    /// N(0, 1) draws for the actions and, when imagining, the video tokens.
    action_noise: Vec<f32>,
    token_noise: Option<Vec<f32>>,
    ticket: Ticket,
}

/// What a request is, carried unchanged into its answer.
#[derive(Debug, Clone, Copy)]
struct Ticket {
    observation_ns: u64,
    /// The step the observation was taken at (see [`ActionSchedule`]).
    step: u64,
    /// Where the observation is on the clock real frames are matched on.
    watch_t: u64,
    /// The episode (or run) the request belongs to; answers of an earlier one are dropped.
    generation: u64,
    imagine: bool,
    /// The followers run this chunk (policy mode); otherwise it is only shown.
    execute: bool,
}

/// Work for the inference thread.
enum Job {
    Infer(Request),
    /// The tokenizer's reconstruction of an imagination's real future
    /// (`frames`: the observed frame, then the real ones).
    Reconstruct {
        id: u64,
        frames: Vec<Vec<u8>>,
    },
}

enum Done {
    Inferred(Answer),
    Reconstructed { id: u64, frames: Vec<Vec<u8>> },
}

struct Answer {
    actions: Vec<Vec<f32>>,
    /// Decoded imagined future frames (RGB at the policy's size).
    imagined: Option<Vec<Vec<u8>>>,
    ticket: Ticket,
    took: Duration,
    /// The frame the imagination started from.
    observed: Option<Vec<u8>>,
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

/// Where the node is in simulated or wall-clock time.
struct Clock {
    /// A lockstep sim: a step is one command, taken when the sim has answered the last.
    lockstep: bool,
    period_ns: u64,
    origin_ns: u64,
    /// Lockstep: commands sent in this episode.
    sent: u64,
    /// Lockstep: the sim has stepped (or reset) since the last command.
    sim_answered: bool,
    /// Wall clock: the last step an action was sent for.
    last_sent: Option<u64>,
}

impl Clock {
    fn step(&self, now: u64) -> u64 {
        match self.lockstep {
            true => self.sent,
            false => now.saturating_sub(self.origin_ns) / self.period_ns,
        }
    }

    /// Whether an action is due now.
    fn due(&self, now: u64) -> bool {
        match self.lockstep {
            true => self.sim_answered,
            false => self.last_sent != Some(self.step(now)),
        }
    }

    fn sent_at(&mut self, now: u64) {
        self.last_sent = Some(self.step(now));
        if self.lockstep {
            self.sent += 1;
            self.sim_answered = false;
        }
    }
}

/// How many steps ahead of a chunk's end to ask for the next, when an answer takes `took`.
fn lead_steps(took: Duration, period_ns: u64, chunk: usize) -> usize {
    let need = (took.as_nanos() as f64 * 1.5 / period_ns as f64).ceil() as usize + 1;
    need.clamp(1, chunk.saturating_sub(1).max(1))
}

pub fn run(bus: &Bus, setup: &Setup, checkpoint: Option<&Path>, tokenizer: Option<&Path>) -> anyhow::Result<()> {
    let dir = checkpoint_dir(setup, checkpoint)?;
    let device = device();
    let policy = Policy::load(&dir, &device).with_context(|| format!("policy checkpoint {}", dir.display()))?;
    let config = policy.config.clone();
    // The node reads the setup file; `--policy DIR` alone leaves it without [policy].
    let spec = setup.policy.clone().unwrap_or_else(|| PolicySpec::new(dir.clone()));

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
    let imagined_len = 4 * config.latent_frames() * config.image_height * config.image_width * 3;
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

    let (req_tx, req_rx) = mpsc::channel::<Job>();
    let (ans_tx, ans_rx) = mpsc::channel::<anyhow::Result<Done>>();
    let worker = std::thread::Builder::new().name("inference".into()).spawn(move || {
        for job in req_rx {
            let done = match job {
                Job::Infer(r) => {
                    let started = Instant::now();
                    infer(&policy, tokenizer.as_ref(), &r).map(|(actions, imagined)| {
                        Done::Inferred(Answer {
                            actions,
                            imagined,
                            ticket: r.ticket,
                            took: started.elapsed(),
                            observed: r.video_frame,
                        })
                    })
                }
                Job::Reconstruct { id, frames } => match tokenizer.as_ref() {
                    Some(tok) => {
                        reconstruct(tok, &frames, &policy.config).map(|frames| Done::Reconstructed { id, frames })
                    }
                    None => Ok(Done::Reconstructed { id, frames: Vec::new() }),
                },
            };
            if ans_tx.send(done).is_err() {
                break;
            }
        }
    })?;
    let mut schedule = ActionSchedule::new(spec.execution());
    tracing::info!(
        "policy {} ({}, chunk {}, {} camera(s) at {}×{}) on {:?}; {}",
        dir.display(),
        config.preset,
        config.chunk,
        config.cameras.len(),
        config.image_height,
        config.image_width,
        device,
        schedule.execution().describe()
    );

    let mut ticker = Ticker::new(setup.control_hz);
    // A lockstep sim takes one step per command and waits while the policy thinks.
    let lockstep = setup.sim.as_ref().is_some_and(|s| !s.realtime);
    let mut clock = Clock { lockstep, period_ns, origin_ns: now_ns(), sent: 0, sim_answered: false, last_sent: None };
    let wake = bus.wake_listener()?;
    let mut mode = Mode::Hold;
    let mut frames: Vec<Option<Vec<u8>>> = vec![None; cameras.len()];
    let mut frame_times: Vec<u64> = vec![0; cameras.len()];
    let mut in_flight = false;
    let mut latency_ms: Vec<f64> = Vec::new();
    let (mut last_imagine, mut last_imagine_step) = (Instant::now(), None::<u64>);
    let steps_per_imagination = (setup.control_hz / spec.imagine_hz.max(1e-9)).round().max(1.0) as u64;
    let (mut episode, mut generation, mut episode_over) = (None::<u32>, 0u64, false);
    // Noise comes from a seed: the episode's in a sim, so an evaluation replays exactly.
    let mut rng = StdRng::seed_from_u64(now_ns());
    let (mut ran_out, mut running) = (0u64, false);
    // Latest inference times, for how early to ask for the next chunk.
    let (mut predict_took, mut imagine_took) = (Duration::ZERO, None::<Duration>);
    // The sim's step count: the clock imagined and real frames are matched on in lockstep.
    let mut sim_step = 0u64;

    while !signals::stop_requested() {
        let now = if lockstep {
            wake.wait(Duration::from_nanos(period_ns));
            now_ns()
        } else {
            ticker.wait()
        };
        while let Some(m) = mode_in.try_recv()? {
            if m.mode != Mode::Policy && mode == Mode::Policy {
                schedule.clear();
            }
            mode = m.mode;
        }
        // Read before the states: the sim publishes a step's states, then its status.
        if let Some(sub) = sim_status.as_mut() {
            while let Some(st) = sub.try_recv()? {
                if st.episode == u32::MAX {
                    continue;
                }
                if episode != Some(st.episode) {
                    // A new episode: nothing of the last one is executed.
                    episode = Some(st.episode);
                    generation += 1;
                    schedule.clear();
                    if let Some(r) = reality.as_mut() {
                        r.clear();
                    }
                    (clock.sent, last_imagine_step, running) = (0, None, false);
                    if lockstep {
                        rng = StdRng::seed_from_u64(u64::from(st.seed));
                    }
                    tracing::debug!("episode {} (seed {}): policy starts afresh", st.episode, st.seed);
                }
                clock.sim_answered = true;
                sim_step = u64::from(st.step);
                // Its last step is taken: nothing more until the next episode.
                episode_over = st.step as usize > EPISODE_STEPS;
            }
        }
        for (i, (cam, slot)) in cameras.iter_mut().zip(frames.iter_mut()).enumerate() {
            if let Some(sample) = cam.latest()? {
                let h = sample.header();
                if h.format != PixelFormat::Rgb8 {
                    bail!("the policy needs RGB frames; a camera sends {:?}", h.format);
                }
                let rgb = to_policy_rgb(sample.bytes(), h, config.image_height, config.image_width);
                if let (true, Some(r)) = (i == video_index, reality.as_mut()) {
                    let t = if lockstep { sim_step * period_ns } else { h.header.timestamp_ns };
                    r.frame(t, &rgb, &req_tx)?;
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
        while let Ok(done) = ans_rx.try_recv() {
            let mut answer = match done? {
                Done::Inferred(a) => a,
                Done::Reconstructed { id, frames } => {
                    if let Some(r) = reality.as_mut() {
                        r.reconstructed(id, &frames)?;
                    }
                    continue;
                }
            };
            in_flight = false;
            let t = answer.ticket;
            if t.generation != generation {
                tracing::debug!("dropped a chunk of the last episode");
                continue;
            }
            if let (Some(out), Some(imagined)) = (imagined_out.as_mut(), answer.imagined.as_ref()) {
                let refs: Vec<&[u8]> = imagined.iter().map(|f| f.as_slice()).collect();
                publish_frames(out, &refs, t.observation_ns, stride_ns, config.image_height, config.image_width)?;
                if let (Some(r), Some(observed)) = (reality.as_mut(), answer.observed.take()) {
                    r.imagined(t.watch_t, t.observation_ns, observed, imagined.clone(), &req_tx)?;
                }
            }
            match t.imagine {
                true => imagine_took = Some(answer.took),
                false => predict_took = answer.took,
            }
            latency_ms.push(answer.took.as_secs_f64() * 1e3);
            let execute = t.execute && mode == Mode::Policy;
            publish_chunk(&mut chunks_out, &answer, period_ns, execute)?;
            if execute {
                schedule.push(t.step, answer.actions);
            }
        }

        let step = clock.step(now);
        let ready = frames.iter().all(|f| f.is_some())
            && arms.iter().all(|a| a.latest.is_some())
            && (sim_status.is_none() || episode.is_some())
            && !episode_over
            // In lockstep an observation is the sim's answer to the last command.
            && (!lockstep || clock.sim_answered);
        if ready && !in_flight {
            let imagine_est = imagine_took.unwrap_or(predict_took * 3);
            let imagination_due = spec.imagine_hz > 0.0
                && match lockstep && mode == Mode::Policy {
                    // Simulated time: every `steps_per_imagination` steps.
                    true => last_imagine_step.is_none_or(|s| step >= s + steps_per_imagination),
                    false => last_imagine.elapsed().as_secs_f64() >= 1.0 / spec.imagine_hz,
                };
            // In policy mode a chunk is imagined only when asked for early enough.
            let lead = |took: Duration| match (lockstep, spec.prefetch_actions) {
                (true, _) => 0,
                (false, Some(n)) => n,
                (false, None) => lead_steps(took, period_ns, config.chunk),
            };
            let imagine_fits = lockstep || lead(imagine_est) < config.chunk.saturating_sub(1);
            let (execute, imagine) = match mode == Mode::Policy {
                true => {
                    let imagine = imagination_due && imagine_fits;
                    let took = if imagine { imagine_est } else { predict_took };
                    let execute = schedule.wants_chunk(step, lead(took));
                    (execute, imagine && execute)
                }
                false => (false, imagination_due),
            };
            if execute || imagine {
                let mut images = Vec::with_capacity(frames.len() * 3 * config.image_height * config.image_width);
                for f in frames.iter().flatten() {
                    shifted_chw(f, config.image_height, config.image_width, 0, 0, &mut images);
                }
                let qpos: Vec<f32> = arms.iter().flat_map(|a| a.latest.expect("ready").positions().to_vec()).collect();
                if imagine {
                    (last_imagine, last_imagine_step) = (Instant::now(), Some(step));
                }
                let action_noise = seeded::normal(&mut rng, config.chunk * config.action_dim, 0.0, 1.0);
                let with_tokens = imagine || policy_needs_video(&config);
                // The frame the decoded future starts from, when there is one.
                let video_frame = match (imagined_out.is_some(), with_tokens) {
                    (true, true) => frames.get(video_index).cloned().flatten(),
                    _ => None,
                };
                let token_noise =
                    with_tokens.then(|| seeded::normal(&mut rng, config.video_tokens() * config.token_dim(), 0.0, 1.0));
                let watch_t = if lockstep { sim_step * period_ns } else { frame_times[video_index] };
                req_tx
                    .send(Job::Infer(Request {
                        images,
                        qpos,
                        video_frame,
                        action_noise,
                        token_noise,
                        ticket: Ticket {
                            // On the wall clock (a sim stamps its own): the report's latency is observation → chunk.
                            observation_ns: now_ns(),
                            step,
                            watch_t,
                            generation,
                            imagine,
                            execute,
                        },
                    }))
                    .context("the inference thread ended")?;
                in_flight = true;
            }
        }

        // In lockstep a step waits for the chunk asked for at it (temporal ensembling).
        let waiting = lockstep && schedule.wants_chunk(step, 0);
        if mode == Mode::Policy && clock.due(now) && !waiting && !episode_over {
            match schedule.action(step) {
                Some(action) => {
                    let mut offset = 0;
                    for a in &mut arms {
                        let mut cmd = ArmCommand::position_target(&action[offset..offset + a.joints]);
                        cmd.header.timestamp_ns = now;
                        a.commands.publish(cmd)?;
                        offset += a.joints;
                    }
                    clock.sent_at(now);
                    running = true;
                }
                // The arm nodes' watchdogs hold the followers until the next chunk
                // (a lockstep sim simply waits for it).
                None if running => {
                    ran_out += 1;
                    running = false;
                }
                None => {}
            }
        }
    }
    drop(req_tx);
    let _ = worker.join();
    latency_ms.sort_by(f64::total_cmp);
    tracing::info!(
        "policy: {} chunks, inference p50 {:.0} ms, p90 {:.0} ms; ran out of actions {ran_out} time(s){}",
        latency_ms.len(),
        stats::percentile(&latency_ms, 0.5),
        stats::percentile(&latency_ms, 0.9),
        if lockstep { " (lockstep: the sim waited)" } else { "" }
    );
    Ok(())
}

/// Full attention lets the actions see the video tokens: every chunk denoises both.
fn policy_needs_video(c: &foresight_core::policy::PolicyConfig) -> bool {
    c.attention == foresight_core::policy::AttentionMask::Full
}

/// Raw joint targets per action, and the imagined frames (RGB) when there are any.
type Inferred = (Vec<Vec<f32>>, Option<Vec<Vec<u8>>>);

/// One request on the inference thread: the actions, and the imagined frames
/// when the request imagines and a tokenizer decodes.
fn infer(policy: &Policy, tokenizer: Option<&VideoTokenizer>, r: &Request) -> anyhow::Result<Inferred> {
    let c = &policy.config;
    let dev = policy.device();
    let obs = Observation {
        images: Tensor::from_slice(&r.images, (1, c.cameras.len(), 3, c.image_height, c.image_width), dev)?,
        qpos: Tensor::from_slice(&r.qpos, (1, c.state_dim), dev)?,
    };
    let noise = Noise {
        actions: Some(Tensor::from_slice(&r.action_noise, (1, c.chunk, c.action_dim), dev)?),
        tokens: match &r.token_noise {
            Some(t) => Some(Tensor::from_slice(t, (1, c.video_tokens(), c.token_dim()), dev)?),
            None => None,
        },
    };
    let p = if r.ticket.imagine || policy.chunk_needs_video() {
        policy.imagine(&obs, &noise)?
    } else {
        policy.predict(&obs, &noise)?
    };
    let actions = p.actions.squeeze(0)?.to_vec2::<f32>()?;
    let imagined = match (tokenizer, &p.tokens, &r.video_frame) {
        (Some(tok), Some(tokens), Some(frame)) => {
            let started = Instant::now();
            let current = current_codes(tok, frame, c.image_height, c.image_width)?;
            let frames = imagined_frames(tok, &current, &tokens.squeeze(0)?, c.video.patch, c.patch_grid())?;
            tracing::debug!(
                "decoded {} imagined frames in {:.0} ms",
                frames.dim(0)?,
                started.elapsed().as_secs_f64() * 1e3
            );
            Some(tensor_to_frames(&frames)?)
        }
        _ => None,
    };
    Ok((actions, imagined))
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

/// A camera frame (rows `stride` bytes apart) as packed RGB at the policy's size.
fn to_policy_rgb(bytes: &[u8], h: &FrameHeader, to_h: usize, to_w: usize) -> Vec<u8> {
    let (w, rows, stride) = (h.width as usize, h.height as usize, h.stride as usize);
    let mut packed = Vec::with_capacity(w * rows * 3);
    for y in 0..rows {
        packed.extend_from_slice(&bytes[y * stride..y * stride + w * 3]);
    }
    resize_rgb(&packed, rows, w, to_h, to_w)
}
