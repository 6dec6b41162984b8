//! Imagination against reality in the policy node: imagined frames wait
//! for the real ones, the inference thread reconstructs the real future,
//! and the scores and the real frames go out beside the imagination.

use std::collections::HashMap;
use std::sync::mpsc;

use anyhow::Context;
use foresight_core::policy::imagination::{Arrived, FutureWatch, HorizonScores};
use foresight_core::tokenizer::patching::{frames_to_tensor, tensor_to_frames};
use foresight_core::tokenizer::VideoTokenizer;
use foresight_runtime::bus::{topic, Bus, Publisher, SlicePublisher};
use foresight_runtime::msg::{ImaginationScore, ImaginedHeader, PixelFormat};

use super::Job;

/// Imagination against reality: imagined frames wait in a [`FutureWatch`]
/// for the real ones (times on the sim's step clock in lockstep, capture
/// times otherwise); the inference thread reconstructs the real future
/// through the tokenizer, and the scores and real frames go out beside the
/// imagination.
pub(super) struct Reality {
    watch: FutureWatch,
    /// Imaginations whose future has arrived, waiting for the reconstruction,
    /// with their observation's wall time (their bus messages' key).
    reconstructing: HashMap<u64, (Arrived, u64)>,
    observation_ns: HashMap<u64, u64>,
    real_out: SlicePublisher<ImaginedHeader>,
    score_out: Publisher<ImaginationScore>,
    stride_ns: u64,
    size: (usize, usize),
}

impl Reality {
    pub(super) fn new(
        bus: &Bus,
        strip_len: usize,
        c: &foresight_core::policy::PolicyConfig,
        period_ns: u64,
        stride_ns: u64,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            watch: FutureWatch::new(c.video.predict_frames as u64 * period_ns + stride_ns),
            reconstructing: HashMap::new(),
            observation_ns: HashMap::new(),
            real_out: bus.slice_publisher(topic::POLICY_IMAGINATION_REAL, strip_len)?,
            score_out: bus.publisher(topic::POLICY_IMAGINATION_SCORE)?,
            stride_ns,
            size: c.video_size(),
        })
    }

    /// A new episode: what is pending will not happen.
    pub(super) fn clear(&mut self) {
        let gave_up = self.watch.clear();
        if gave_up > 0 {
            tracing::debug!("{gave_up} imagination(s) of the last episode not scored");
        }
        self.observation_ns.clear();
    }

    /// An imagination made at `watch_t` (the clock real frames come on)
    /// from the frame `observed`; `observation_ns` keys its bus messages.
    pub(super) fn imagined(
        &mut self,
        watch_t: u64,
        observation_ns: u64,
        observed: Vec<u8>,
        frames: Vec<Vec<u8>>,
        jobs: &mpsc::Sender<Job>,
    ) -> anyhow::Result<()> {
        let (id, arrived) = self.watch.imagined(watch_t, self.stride_ns, observed, frames);
        self.observation_ns.insert(id, observation_ns);
        self.reconstruct(arrived, jobs)
    }

    pub(super) fn frame(&mut self, t: u64, rgb: &[u8], jobs: &mpsc::Sender<Job>) -> anyhow::Result<()> {
        let arrived = self.watch.frame(t, rgb);
        self.reconstruct(arrived, jobs)
    }

    fn reconstruct(&mut self, arrived: Vec<Arrived>, jobs: &mpsc::Sender<Job>) -> anyhow::Result<()> {
        for a in arrived {
            let frames = std::iter::once(a.observed.clone()).chain(a.real.iter().cloned()).collect();
            jobs.send(Job::Reconstruct { id: a.id, frames }).context("the inference thread ended")?;
            let obs_ns = self.observation_ns.remove(&a.id).unwrap_or(0);
            self.reconstructing.insert(a.id, (a, obs_ns));
        }
        Ok(())
    }

    /// The reconstruction came back (empty without one): score and publish.
    pub(super) fn reconstructed(&mut self, id: u64, frames: &[Vec<u8>]) -> anyhow::Result<()> {
        let Some((a, obs_ns)) = self.reconstructing.remove(&id) else { return Ok(()) };
        let scores = HorizonScores::of(&a, (!frames.is_empty()).then_some(frames));
        let real: Vec<&[u8]> = a.real.iter().map(|f| f.as_slice()).collect();
        publish_frames(&mut self.real_out, &real, obs_ns, self.stride_ns, self.size.0, self.size.1)?;
        self.score_out.publish(ImaginationScore::new(obs_ns, self.stride_ns, &(&scores).into()))?;
        Ok(())
    }
}

/// The tokenizer's reconstruction of an observed frame and its real future
/// (one clip of 1 + 4k frames), without the observed frame.
pub(super) fn reconstruct(
    tok: &VideoTokenizer,
    frames: &[Vec<u8>],
    c: &foresight_core::policy::PolicyConfig,
) -> anyhow::Result<Vec<Vec<u8>>> {
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let (h, w) = c.video_size();
    let clip = frames_to_tensor(&refs, h, w, tok.device())?;
    let decoded = tok.decode(&tok.encode(&clip)?)?.squeeze(0)?;
    let n = decoded.dim(0)?;
    Ok(tensor_to_frames(&decoded.narrow(0, 1, n - 1)?)?)
}

/// Frames `stride_ns` apart from the observation on (imagined, or the real
/// ones at the same times), one after another.
pub(super) fn publish_frames(
    out: &mut SlicePublisher<ImaginedHeader>,
    frames: &[&[u8]],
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
