//! The policy node: camera frames and follower states in, action chunks out.
//! In policy mode it executes each chunk open loop at the control rate; the
//! arm nodes' safety gates still clamp, limit the step and hold the arm when
//! commands stop. Inference runs on its own thread, started before the
//! current chunk runs out, so the next chunk is ready in time.

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use foresight_core::bus::{topic, Bus, Publisher, SlicePublisher, SliceSubscriber, Subscriber};
use foresight_core::clock::{now_ns, Ticker};
use foresight_core::msg::{
    ActionChunk, ArmCommand, ArmState, ControlMode, FrameHeader, ImaginedHeader, Mode, PixelFormat,
};
use foresight_core::policy::train::{resize_rgb, shifted_chw};
use foresight_core::policy::{Noise, Observation, Policy};
use foresight_core::setup::{PolicySpec, Setup};
use foresight_core::tokenizer::imagine::{check_compatible, current_codes, imagined_frames};
use foresight_core::tokenizer::patching::tensor_to_frames;
use foresight_core::tokenizer::VideoTokenizer;

use crate::signals;

/// Overrides the setup's `[policy] checkpoint` (set by `foresight run --policy DIR`).
pub const ENV_CHECKPOINT: &str = "FORESIGHT_POLICY_CHECKPOINT";
/// Overrides the setup's tokenizer for imagined frames (`foresight run --tokenizer DIR`).
pub const ENV_TOKENIZER: &str = "FORESIGHT_POLICY_TOKENIZER";

pub fn checkpoint_dir(setup: &Setup) -> anyhow::Result<PathBuf> {
    match std::env::var_os(ENV_CHECKPOINT) {
        Some(dir) => Ok(PathBuf::from(dir)),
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
    observation_ns: u64,
    imagine: bool,
}

struct Answer {
    actions: Vec<Vec<f32>>,
    /// Decoded imagined future frames (RGB at the policy's size).
    imagined: Option<Vec<Vec<u8>>>,
    observation_ns: u64,
    imagine: bool,
    took: Duration,
}

/// The tokenizer for imagined frames: the environment's, else the setup's.
fn tokenizer_dir(setup: &Setup) -> Option<PathBuf> {
    std::env::var_os(ENV_TOKENIZER).map(PathBuf::from).or_else(|| setup.policy_tokenizer())
}

struct Arm {
    joints: usize,
    states: Subscriber<ArmState>,
    commands: Publisher<ArmCommand>,
    latest: Option<ArmState>,
    /// A state arrived since the last command (lockstep sims step per command).
    fresh: bool,
}

struct Running {
    chunk: Vec<Vec<f32>>,
    observation_ns: u64,
    next: usize,
}

pub fn run(bus: &Bus, setup: &Setup) -> anyhow::Result<()> {
    let dir = checkpoint_dir(setup)?;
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
            fresh: false,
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
    let tokenizer = match tokenizer_dir(setup) {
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

    let (req_tx, req_rx) = mpsc::channel::<Request>();
    let (ans_tx, ans_rx) = mpsc::channel::<anyhow::Result<Answer>>();
    let worker = std::thread::Builder::new().name("inference".into()).spawn(move || {
        for r in req_rx {
            let started = Instant::now();
            let answer = infer(&policy, tokenizer.as_ref(), &r).map(|(actions, imagined)| Answer {
                actions,
                imagined,
                observation_ns: r.observation_ns,
                imagine: r.imagine,
                took: started.elapsed(),
            });
            if ans_tx.send(answer).is_err() {
                break;
            }
        }
    })?;
    tracing::info!(
        "policy {} ({}, chunk {}, {} camera(s) at {}×{}) on {:?}",
        dir.display(),
        config.preset,
        config.chunk,
        config.cameras.len(),
        config.image_height,
        config.image_width,
        device
    );

    let period_ns = (1e9 / setup.control_hz) as u64;
    let mut ticker = Ticker::new(setup.control_hz);
    // A lockstep sim takes one step per command: one action per fresh state,
    // not per wall-clock period (it idles, holding, while the policy thinks).
    let lockstep = setup.sim.as_ref().is_some_and(|s| !s.realtime);
    let wake = bus.wake_listener()?;
    let mut mode = Mode::Hold;
    let mut frames: Vec<Option<Vec<u8>>> = vec![None; cameras.len()];
    let mut running: Option<Running> = None;
    let mut in_flight = false;
    let mut latency_ms: Vec<f64> = Vec::new();
    let mut last_imagine = Instant::now();
    let mut prefetch = spec.prefetch_actions.unwrap_or(config.chunk / 2).max(1);
    let mut ran_out = 0u64;
    // Latest inference times: imagination must not make the next chunk late.
    let (mut predict_took, mut imagine_took) = (Duration::ZERO, None::<Duration>);

    while !signals::stop_requested() {
        let now = if lockstep {
            wake.wait(Duration::from_nanos(period_ns));
            now_ns()
        } else {
            ticker.wait()
        };
        while let Some(m) = mode_in.try_recv()? {
            if m.mode != Mode::Policy && mode == Mode::Policy {
                running = None;
            }
            mode = m.mode;
        }
        for (cam, slot) in cameras.iter_mut().zip(frames.iter_mut()) {
            if let Some(sample) = cam.latest()? {
                let h = sample.header();
                if h.format != PixelFormat::Rgb8 {
                    bail!("the policy needs RGB frames; a camera sends {:?}", h.format);
                }
                *slot = Some(to_policy_rgb(sample.bytes(), h, config.image_height, config.image_width));
            }
        }
        for a in &mut arms {
            if let Some(s) = a.states.latest()? {
                a.latest = Some(s);
                a.fresh = true;
            }
        }
        while let Ok(answer) = ans_rx.try_recv() {
            let answer = answer?;
            in_flight = false;
            if let (Some(out), Some(frames)) = (imagined_out.as_mut(), answer.imagined.as_ref()) {
                let stride_ns = config.video.frame_stride as u64 * period_ns;
                publish_imagined(
                    out,
                    frames,
                    answer.observation_ns,
                    stride_ns,
                    config.image_height,
                    config.image_width,
                )?;
            }
            if answer.imagine {
                tracing::debug!("imagined in {:.0} ms", answer.took.as_secs_f64() * 1e3);
                imagine_took = Some(answer.took);
                continue;
            }
            predict_took = answer.took;
            let took_ms = answer.took.as_secs_f64() * 1e3;
            latency_ms.push(took_ms);
            if spec.prefetch_actions.is_none() {
                // Start the next inference early enough for it to finish, with margin.
                let need = (answer.took.as_nanos() as f64 * 1.5 / period_ns as f64).ceil() as usize + 1;
                prefetch = need.clamp(1, config.chunk.saturating_sub(1).max(1));
            }
            publish_chunk(&mut chunks_out, &answer, period_ns)?;
            if mode == Mode::Policy {
                // Actions meant for the time spent inferring are already past.
                let late = match lockstep {
                    true => 0,
                    false => (now_ns().saturating_sub(answer.observation_ns) / period_ns) as usize,
                };
                running = Some(Running { chunk: answer.actions, observation_ns: answer.observation_ns, next: late });
            }
        }
        let ready = frames.iter().all(|f| f.is_some()) && arms.iter().all(|a| a.latest.is_some());
        let remaining = running.as_ref().map_or(0, |r| r.chunk.len().saturating_sub(r.next));
        if ready && !in_flight {
            let want_chunk = mode == Mode::Policy && remaining <= prefetch;
            // In policy mode only while the current chunk outlasts an imagination
            // plus the next prediction (imagine is about 3× predict).
            let imagine_cost = imagine_took.unwrap_or(predict_took * 3) + predict_took;
            let fits =
                mode != Mode::Policy || Duration::from_nanos(remaining as u64 * period_ns) > imagine_cost.mul_f64(1.5);
            let want_imagination =
                fits && spec.imagine_hz > 0.0 && last_imagine.elapsed().as_secs_f64() >= 1.0 / spec.imagine_hz;
            if want_chunk || want_imagination {
                let mut images = Vec::with_capacity(frames.len() * 3 * config.image_height * config.image_width);
                for f in frames.iter().flatten() {
                    shifted_chw(f, config.image_height, config.image_width, 0, 0, &mut images);
                }
                let qpos: Vec<f32> = arms.iter().flat_map(|a| a.latest.expect("ready").positions().to_vec()).collect();
                // On the wall clock (a sim stamps its own): the report's latency is observation → chunk.
                let observation_ns = now_ns();
                let imagine = !want_chunk;
                if imagine {
                    last_imagine = Instant::now();
                }
                let video_frame = imagined_out.as_ref().and_then(|_| frames.get(video_index).cloned().flatten());
                req_tx
                    .send(Request { images, qpos, video_frame, observation_ns, imagine })
                    .context("the inference thread ended")?;
                in_flight = true;
            }
        }
        if mode == Mode::Policy {
            let step_now = !lockstep || arms.iter().all(|a| a.fresh);
            if let (Some(r), true) = (running.as_mut(), step_now) {
                if !lockstep {
                    // The action for this tick: open loop, one per control period.
                    let due = (now.saturating_sub(r.observation_ns) / period_ns) as usize;
                    r.next = r.next.max(due.min(r.chunk.len()));
                }
                arms.iter_mut().for_each(|a| a.fresh = false);
                if let Some(action) = r.chunk.get(r.next) {
                    let mut offset = 0;
                    for a in &mut arms {
                        let mut cmd = ArmCommand::position_target(&action[offset..offset + a.joints]);
                        cmd.header.timestamp_ns = now;
                        a.commands.publish(cmd)?;
                        offset += a.joints;
                    }
                    r.next += 1;
                } else {
                    // The arm nodes' watchdogs hold the followers until the next chunk.
                    ran_out += 1;
                    running = None;
                }
            }
        }
    }
    drop(req_tx);
    let _ = worker.join();
    latency_ms.sort_by(f64::total_cmp);
    let pick = |q: f64| latency_ms.get(((latency_ms.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(0.0);
    tracing::info!(
        "policy: {} chunks, inference p50 {:.0} ms, p90 {:.0} ms; ran out of actions {ran_out} time(s)",
        latency_ms.len(),
        pick(0.5),
        pick(0.9)
    );
    Ok(())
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
    let p = if r.imagine || policy.chunk_needs_video() {
        policy.imagine(&obs, &Noise::default())?
    } else {
        policy.predict(&obs, &Noise::default())?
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

/// Imagined frames, one after another, `stride_ns` apart from the observation on.
fn publish_imagined(
    out: &mut SlicePublisher<ImaginedHeader>,
    frames: &[Vec<u8>],
    observation_ns: u64,
    stride_ns: u64,
    height: usize,
    width: usize,
) -> anyhow::Result<()> {
    let mut header = ImaginedHeader {
        observation_ns,
        frame_period_ns: stride_ns,
        frames: frames.len() as u32,
        width: width as u32,
        height: height as u32,
        format: PixelFormat::Rgb8,
        ..Default::default()
    };
    header.header.timestamp_ns = observation_ns;
    let len: usize = frames.iter().map(|f| f.len()).sum();
    out.publish_with(header, len, |bytes| {
        for (dst, f) in bytes.chunks_mut(height * width * 3).zip(frames) {
            dst.copy_from_slice(f);
        }
    })?;
    Ok(())
}

fn publish_chunk(out: &mut Publisher<ActionChunk>, answer: &Answer, period_ns: u64) -> anyhow::Result<()> {
    let mut chunk = ActionChunk {
        observation_ns: answer.observation_ns,
        period_ns,
        horizon: answer.actions.len().min(foresight_core::msg::MAX_HORIZON) as u32,
        action_dim: answer.actions.first().map_or(0, |a| a.len()) as u32,
        ..Default::default()
    };
    chunk.header.timestamp_ns = answer.observation_ns;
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
