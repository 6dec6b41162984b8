//! The policy as the console hears it: its chunks (latency, which were
//! executed, a hash of the executed actions, their end-effector paths in the
//! `.rrd`), its imagined futures and, once they have happened, the real
//! frames and the scores, for the report and the `.rrd`.

use foresight_core::policy::imagination::{ImaginationReport, ImaginationTally};
use foresight_runtime::bus::{topic, Bus, SliceSubscriber, Subscriber};
use foresight_runtime::kinematics::PlacedArm;
use foresight_runtime::msg::{ActionChunk, ImaginationScore, ImaginedHeader};
use foresight_runtime::setup::Setup;
use foresight_runtime::stats::{percentile, LatencySummary};

use crate::report::PolicyReport;
use crate::rrd::RrdLog;

pub struct PolicyWatch {
    chunks: Subscriber<ActionChunk>,
    /// Observation → chunk published, per chunk.
    latency_ms: Vec<f64>,
    /// Chunks the followers ran (the rest were imagined in teleop or hold).
    executed: usize,
    /// FNV-1a of the executed chunks' actions, in order: two evaluations
    /// with the same seed must agree on it.
    digest: u64,
    /// The run was in policy mode at some point.
    pub entered: bool,
    /// Decoded imagined future frames (when the policy has a tokenizer).
    imagined: SliceSubscriber<ImaginedHeader>,
    imagined_count: usize,
    /// The real frames at the imagined times, and how the imagination scored.
    real: SliceSubscriber<ImaginedHeader>,
    scores: Subscriber<ImaginationScore>,
    tally: Option<ImaginationTally>,
    /// Per follower: name, joints and, when it can be drawn, its chain, for
    /// the chunk's end-effector paths in the `.rrd`.
    arms: Vec<(String, usize, Option<PlacedArm>)>,
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for b in bytes {
        h = (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl PolicyWatch {
    pub fn new(bus: &Bus, setup: &Setup) -> anyhow::Result<Self> {
        Ok(Self {
            chunks: bus.subscriber(topic::POLICY_CHUNK)?,
            latency_ms: Vec::new(),
            executed: 0,
            digest: FNV_OFFSET,
            entered: false,
            imagined: bus.slice_subscriber(topic::POLICY_IMAGINATION)?,
            imagined_count: 0,
            real: bus.slice_subscriber(topic::POLICY_IMAGINATION_REAL)?,
            scores: bus.subscriber(topic::POLICY_IMAGINATION_SCORE)?,
            tally: None,
            arms: setup
                .followers()
                .into_iter()
                .zip(foresight_runtime::kinematics::placed_followers(setup))
                .map(|(f, placed)| (f.name, f.lower.len(), placed))
                .collect(),
        })
    }

    /// Takes what arrived; logs it when there is a recording.
    pub fn poll(&mut self, rrd: Option<&RrdLog>) -> anyhow::Result<()> {
        while let Some(c) = self.chunks.try_recv()? {
            self.latency_ms.push(c.header.publish_ns.saturating_sub(c.observation_ns) as f64 / 1e6);
            if c.executing != 0 {
                self.executed += 1;
                self.digest = c.rows().iter().flatten().fold(self.digest, |h, v| fnv1a(h, &v.to_bits().to_le_bytes()));
            }
            if let Some(rrd) = rrd {
                log_tool_paths(rrd, &self.arms, &c)?;
            }
        }
        while let Some(strip) = self.imagined.try_recv()? {
            self.imagined_count += 1;
            if let Some(rrd) = rrd {
                rrd.imagined(strip.header(), strip.bytes())?;
            }
        }
        while let Some(strip) = self.real.try_recv()? {
            if let Some(rrd) = rrd {
                rrd.real_future(strip.header(), strip.bytes())?;
            }
        }
        while let Some(score) = self.scores.try_recv()? {
            let scores = score.scores();
            let period_s = score.frame_period_ns as f64 / 1e9;
            self.tally.get_or_insert_with(|| ImaginationTally::new(period_s)).add(&scores);
            if let Some(rrd) = rrd {
                rrd.imagination_scores(score.observation_ns, score.frame_period_ns, &scores)?;
            }
        }
        Ok(())
    }

    pub fn report(&mut self) -> PolicyReport {
        self.latency_ms.sort_by(f64::total_cmp);
        let l = &self.latency_ms;
        PolicyReport {
            chunks: l.len(),
            executed_chunks: self.executed,
            executed_digest: format!("{:016x}", self.digest),
            inference_ms: LatencySummary {
                p50: percentile(l, 0.5),
                p99: percentile(l, 0.99),
                max: l.last().copied().unwrap_or(0.0),
            },
            inference_p90_ms: percentile(l, 0.9),
            imagined: self.imagined_count,
        }
    }

    /// The report's `imagination` section, once an imagination was scored;
    /// `unfinished`: those whose future never came (the run or the episode ended first).
    pub fn imagination(&self) -> Option<ImaginationReport> {
        let mut r = self.tally.as_ref()?.report();
        r.unfinished = (self.imagined_count as u64).saturating_sub(r.scored);
        Some(r)
    }
}

/// The chunk's end-effector path of every drawable follower, as a 3-D line
/// at the chunk's observation time (the window draws the same paths).
fn log_tool_paths(rrd: &RrdLog, arms: &[(String, usize, Option<PlacedArm>)], c: &ActionChunk) -> anyhow::Result<()> {
    let actions = c.rows();
    let mut offset = 0;
    for (name, joints, placed) in arms {
        if let Some(arm) = placed {
            let path = arm.tool_path(&actions, offset, *joints);
            if path.len() > 1 {
                let points: Vec<[f32; 3]> = path.iter().map(|p| [p.x as f32, p.y as f32, p.z as f32]).collect();
                rrd.path3d(&format!("policy/ee_path/{name}"), c.observation_ns, &points)?;
            }
        }
        offset += joints;
    }
    Ok(())
}
