//! The window's own subscriptions: every stream it shows, read without
//! blocking once per frame into the [`Model`].

use std::time::{Duration, Instant};

use foresight_runtime::bus::{topic, Bus, SliceSubscriber, StreamStats, Subscriber};
use foresight_runtime::clock::{now_ns, seconds_since};
use foresight_runtime::msg::{
    ActionChunk, ArmState, ControlMode, FrameHeader, ImaginationScore, ImaginedHeader, RecorderStatus,
};
use foresight_runtime::setup::Setup;

use crate::model::{ArmView, CameraView, ChunkView, Compared, ImaginedFrames, Model, PolicyView, StreamStatus};

struct ArmPorts {
    follower: Subscriber<ArmState>,
    leader: Option<Subscriber<ArmState>>,
}

struct PolicyPorts {
    chunks: Subscriber<ActionChunk>,
    imagined: SliceSubscriber<ImaginedHeader>,
    real: SliceSubscriber<ImaginedHeader>,
    scores: Subscriber<ImaginationScore>,
    /// Recent imaginations, for pairing with their real futures.
    recent: std::collections::VecDeque<ImaginedFrames>,
}

/// The frames of an imagined-frames sample, if it holds what its header says.
fn strip_frames(h: &ImaginedHeader, bytes: &[u8], observation_s: f64, version: u64) -> Option<ImaginedFrames> {
    let (w, hgt, n) = (h.width as usize, h.height as usize, h.frames as usize);
    let size = w * hgt * 3;
    (size > 0 && bytes.len() >= size * n).then(|| ImaginedFrames {
        observation_s,
        frame_period_s: h.frame_period_ns as f64 / 1e9,
        width: w,
        height: hgt,
        frames: bytes[..size * n].chunks_exact(size).map(<[u8]>::to_vec).collect(),
        version,
    })
}

pub struct Feed {
    start_ns: u64,
    cameras: Vec<SliceSubscriber<FrameHeader>>,
    arms: Vec<ArmPorts>,
    policy: Option<PolicyPorts>,
    mode: Subscriber<ControlMode>,
    recorder: Option<Subscriber<RecorderStatus>>,
    last_stats: Instant,
    /// Declared last: dropped after every port made from it.
    _bus: Bus,
}

impl Feed {
    /// Subscribes to what `setup` publishes and lays out the model for it.
    pub fn open(setup: &Setup, start_ns: u64) -> anyhow::Result<(Feed, Model)> {
        let bus = Bus::open(setup.name(), "window")?;
        let mut model = Model { setup: setup.name().to_string(), ..Default::default() };
        let mut cameras = Vec::new();
        for c in setup.cameras() {
            cameras.push(bus.slice_subscriber(&topic::camera_frame(&c.name))?);
            model.cameras.push(CameraView::new(&c.name));
        }
        let mut arms = Vec::new();
        let placed = foresight_runtime::kinematics::placed_followers(setup);
        for (f, kinematics) in setup.followers().into_iter().zip(placed) {
            let leader =
                setup.teleop.iter().find(|p| p.follower.get_ref() == &f.name).map(|p| p.leader.get_ref().clone());
            arms.push(ArmPorts {
                follower: bus.subscriber(&topic::arm_state(&f.name))?,
                leader: match &leader {
                    Some(l) => Some(bus.subscriber(&topic::arm_state(l))?),
                    None => None,
                },
            });
            model.arms.push(ArmView {
                kinematics,
                name: f.name.clone(),
                leader_name: leader,
                lower: f.lower.clone(),
                upper: f.upper.clone(),
                ..Default::default()
            });
        }
        let policy = match &setup.policy {
            Some(_) => {
                let names = setup.joint_names();
                let mut offset = 0;
                let mut arms = Vec::new();
                for f in setup.followers() {
                    let n = f.lower.len();
                    let prefix = format!("{}_", f.name);
                    let joints = names[offset..offset + n]
                        .iter()
                        .map(|j| j.strip_prefix(&prefix).unwrap_or(j).to_string())
                        .collect();
                    arms.push((f.name, joints));
                    offset += n;
                }
                model.policy =
                    Some(PolicyView { has_tokenizer: setup.policy_tokenizer().is_some(), arms, ..Default::default() });
                Some(PolicyPorts {
                    chunks: bus.subscriber(topic::POLICY_CHUNK)?,
                    imagined: bus.slice_subscriber(topic::POLICY_IMAGINATION)?,
                    real: bus.slice_subscriber(topic::POLICY_IMAGINATION_REAL)?,
                    scores: bus.subscriber(topic::POLICY_IMAGINATION_SCORE)?,
                    recent: Default::default(),
                })
            }
            None => None,
        };
        let recorder = match &setup.record {
            Some(_) => {
                model.recorder = Some(None);
                Some(bus.subscriber(topic::RECORDER_STATUS)?)
            }
            None => None,
        };
        let feed = Feed {
            start_ns,
            cameras,
            arms,
            policy,
            mode: bus.subscriber(topic::CONTROL_MODE)?,
            recorder,
            last_stats: Instant::now() - Duration::from_secs(1),
            _bus: bus,
        };
        Ok((feed, model))
    }

    /// Takes everything that arrived since the last call.
    pub fn poll(&mut self, model: &mut Model) -> anyhow::Result<()> {
        let start = self.start_ns;
        let t_s = |ns: u64| seconds_since(start, ns);
        model.now_s = t_s(now_ns());
        for (sub, view) in self.cameras.iter_mut().zip(&mut model.cameras) {
            // Only the newest frame is drawn; older ones are skipped, not copied.
            if let Some(frame) = sub.latest()? {
                let h = *frame.header();
                view.set_frame(h.width as usize, h.height as usize, frame.bytes(), t_s(h.header.timestamp_ns));
            }
        }
        for (ports, view) in self.arms.iter_mut().zip(&mut model.arms) {
            while let Some(s) = ports.follower.try_recv()? {
                view.follower.push(t_s(s.header.timestamp_ns), s.positions(), s.flags);
            }
            if let Some(leader) = &mut ports.leader {
                while let Some(s) = leader.try_recv()? {
                    view.leader.push(t_s(s.header.timestamp_ns), s.positions(), s.flags);
                }
            }
        }
        while let Some(m) = self.mode.try_recv()? {
            model.mode = Some((m.mode, m.reason().to_string()));
        }
        if let (Some(sub), Some(status)) = (&mut self.recorder, &mut model.recorder) {
            if let Some(s) = sub.latest()? {
                *status = Some(s);
            }
        }
        if let (Some(ports), Some(view)) = (&mut self.policy, &mut model.policy) {
            // Every chunk is counted; only the newest is shown.
            let mut newest = None;
            while let Some(c) = ports.chunks.try_recv()? {
                view.chunks += 1;
                newest = Some(c);
            }
            if let Some(c) = newest {
                view.chunk = Some(ChunkView {
                    observation_s: t_s(c.observation_ns),
                    period_s: c.period_ns as f64 / 1e9,
                    actions: c.rows(),
                    latency_ms: c.header.publish_ns.saturating_sub(c.observation_ns) as f64 / 1e6,
                    executing: c.executing != 0,
                });
            }
            while let Some(strip) = ports.imagined.try_recv()? {
                let h = *strip.header();
                let version = view.imagined.as_ref().map_or(0, |i| i.version) + 1;
                if let Some(frames) = strip_frames(&h, strip.bytes(), t_s(h.observation_ns), version) {
                    if ports.recent.len() == 8 {
                        ports.recent.pop_front();
                    }
                    ports.recent.push_back(frames.clone());
                    view.imagined = Some(frames);
                }
            }
            while let Some(strip) = ports.real.try_recv()? {
                let h = *strip.header();
                let at = t_s(h.observation_ns);
                let version = view.compared.as_ref().map_or(0, |c| c.real.version) + 1;
                let imagined = ports.recent.iter().find(|f| f.observation_s == at).cloned();
                if let (Some(imagined), Some(real)) = (imagined, strip_frames(&h, strip.bytes(), at, version)) {
                    let n = real.frames.len();
                    let imagined = ImaginedFrames { version, ..imagined };
                    view.compared =
                        Some(Compared { imagined, real, imagined_db: vec![f64::NAN; n], floor_db: vec![f64::NAN; n] });
                }
            }
            while let Some(score) = ports.scores.try_recv()? {
                if let Some(c) = view.compared.as_mut().filter(|c| c.real.observation_s == t_s(score.observation_ns)) {
                    let s = score.scores();
                    c.imagined_db = s.imagined_db;
                    c.floor_db = s.floor_db;
                }
            }
        }
        if self.last_stats.elapsed() >= Duration::from_millis(500) {
            self.last_stats = Instant::now();
            self.refresh_stats(model);
        }
        Ok(())
    }

    fn refresh_stats(&self, model: &mut Model) {
        let mut put = |s: &StreamStats| {
            let status =
                StreamStatus { rate_hz: s.rate_hz(), drops: s.drops(), latency_p50_us: s.latency.summary().p50 };
            model.streams.insert(s.service.clone(), status);
        };
        self.cameras.iter().for_each(|c| put(c.stats()));
        for a in &self.arms {
            put(a.follower.stats());
            if let Some(l) = &a.leader {
                put(l.stats());
            }
        }
        if let Some(p) = &self.policy {
            put(p.chunks.stats());
            put(p.imagined.stats());
        }
    }
}
