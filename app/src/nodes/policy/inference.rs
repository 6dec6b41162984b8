//! The policy node's inference thread: observations in, action chunks and
//! decoded imagined frames out; and the tokenizer's reconstructions of real
//! futures, which [`super::reality`] scores imaginations against.

use std::sync::mpsc::{self, Receiver, Sender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use foresight_core::policy::{Noise, Observation, Policy};
use foresight_core::tokenizer::imagine::{current_codes, imagined_frames};
use foresight_core::tokenizer::patching::tensor_to_frames;
use foresight_core::tokenizer::VideoTokenizer;
use foresight_runtime::chunk_scheduler;

use super::reality::reconstruct;

pub(super) struct Request {
    pub(super) images: Vec<f32>,
    pub(super) qpos: Vec<f32>,
    /// The video camera's frame at the policy's size, when imagining.
    pub(super) video_frame: Option<Vec<u8>>,
    /// N(0, 1) draws for the actions and, when imagining, the video tokens.
    pub(super) action_noise: Vec<f32>,
    pub(super) token_noise: Option<Vec<f32>>,
    pub(super) ticket: Ticket,
}

/// A request's ticket, and where its observation is on the two clocks.
#[derive(Debug, Clone, Copy)]
pub(super) struct Ticket {
    pub(super) plan: chunk_scheduler::Ticket,
    /// On the wall clock (a sim stamps its own): the report's latency is observation → chunk.
    pub(super) observation_ns: u64,
    /// On the clock real frames are matched on.
    pub(super) watch_t: u64,
}

/// Work for the inference thread.
pub(super) enum Job {
    Infer(Request),
    /// The tokenizer's reconstruction of an imagination's real future
    /// (`frames`: the observed frame, then the real ones).
    Reconstruct {
        id: u64,
        frames: Vec<Vec<u8>>,
    },
}

pub(super) enum Done {
    Inferred(Answer),
    Reconstructed { id: u64, frames: Vec<Vec<u8>> },
}

pub(super) struct Answer {
    pub(super) actions: Vec<Vec<f32>>,
    /// Decoded imagined future frames (RGB at the policy's size).
    pub(super) imagined: Option<Vec<Vec<u8>>>,
    pub(super) ticket: Ticket,
    pub(super) took: Duration,
    /// The frame the imagination started from.
    pub(super) observed: Option<Vec<u8>>,
}

/// The thread, its inbox and its outbox.
pub(super) struct Inference {
    pub(super) jobs: Sender<Job>,
    pub(super) answers: Receiver<anyhow::Result<Done>>,
    pub(super) thread: JoinHandle<()>,
}

impl Inference {
    pub(super) fn spawn(policy: Policy, tokenizer: Option<VideoTokenizer>) -> anyhow::Result<Self> {
        let (jobs, req_rx) = mpsc::channel::<Job>();
        let (ans_tx, answers) = mpsc::channel::<anyhow::Result<Done>>();
        let thread = std::thread::Builder::new().name("inference".into()).spawn(move || {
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
        Ok(Self { jobs, answers, thread })
    }

    /// Lets the thread finish its job and end.
    pub(super) fn finish(self) {
        drop(self.jobs);
        let _ = self.thread.join();
    }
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
    let p = if r.ticket.plan.imagine || policy.chunk_needs_video() {
        policy.imagine(&obs, &noise)?
    } else {
        policy.predict(&obs, &noise)?
    };
    let actions = p.actions.squeeze(0)?.to_vec2::<f32>()?;
    let imagined = match (tokenizer, &p.tokens, &r.video_frame) {
        (Some(tok), Some(tokens), Some(frame)) => {
            let started = Instant::now();
            let (h, w) = c.video_size();
            let current = current_codes(tok, frame, h, w)?;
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
