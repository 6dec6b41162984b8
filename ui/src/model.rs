//! What the window shows, as plain data. [`crate::feed::Feed`] fills it from
//! the bus; tests fill it by hand. Times are seconds since the run started.

use std::collections::{BTreeMap, VecDeque};

use eframe::egui;
use foresight_runtime::msg::{Mode, RecorderStatus};

/// Seconds of joint history the arm plots keep.
pub const HISTORY_S: f64 = 10.0;

/// The latest frame of one camera.
#[derive(Debug, Clone, Default)]
pub struct CameraView {
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// A frame not yet uploaded to its texture: converted once, straight from
    /// the shared-memory sample, and moved into the texture (no other copy).
    pub pending: Option<egui::ColorImage>,
    /// Frames received so far.
    pub frames: u64,
    /// Capture time of the latest frame.
    pub t_s: f64,
}

impl CameraView {
    pub fn new(name: &str) -> Self {
        Self { name: name.to_string(), ..Default::default() }
    }

    /// `rgb`: `height` rows of `width` RGB8 pixels.
    pub fn set_frame(&mut self, width: usize, height: usize, rgb: &[u8], t_s: f64) {
        if rgb.len() < width * height * 3 {
            return;
        }
        self.pending = Some(egui::ColorImage::from_rgb([width, height], &rgb[..width * height * 3]));
        self.width = width;
        self.height = height;
        self.t_s = t_s;
        self.frames += 1;
    }
}

/// Joint positions of one arm over the last [`HISTORY_S`] seconds.
#[derive(Debug, Clone, Default)]
pub struct JointTrace {
    pub samples: VecDeque<(f64, Vec<f32>)>,
    /// [`foresight_runtime::msg::arm_flags`] of the latest state.
    pub flags: u32,
}

impl JointTrace {
    pub fn push(&mut self, t_s: f64, q: &[f32], flags: u32) {
        self.samples.push_back((t_s, q.to_vec()));
        self.flags = flags;
        while self.samples.front().is_some_and(|(t, _)| *t < t_s - HISTORY_S) {
            self.samples.pop_front();
        }
    }

    pub fn latest(&self) -> Option<&[f32]> {
        self.samples.back().map(|(_, q)| q.as_slice())
    }

    /// `(t, q[joint])` points for a plot.
    pub fn joint(&self, joint: usize) -> Vec<[f64; 2]> {
        self.samples.iter().filter(|(_, q)| joint < q.len()).map(|(t, q)| [*t, q[joint] as f64]).collect()
    }
}

/// A follower arm, the leader that drives it (if any) and its limits.
#[derive(Debug, Clone, Default)]
pub struct ArmView {
    pub name: String,
    /// `None`: no robot description, not drawn in 3-D.
    pub kinematics: Option<foresight_runtime::kinematics::PlacedArm>,
    pub leader_name: Option<String>,
    pub lower: Vec<f32>,
    pub upper: Vec<f32>,
    pub follower: JointTrace,
    pub leader: JointTrace,
}

/// The latest action chunk the policy published.
#[derive(Debug, Clone, Default)]
pub struct ChunkView {
    /// The observation the chunk answers; row `k` is the target for
    /// `observation_s + k · period_s`.
    pub observation_s: f64,
    pub period_s: f64,
    /// `actions[k][j]`: step `k`, action dimension `j` (raw units).
    pub actions: Vec<Vec<f32>>,
    /// Observation → published, ms.
    pub latency_ms: f64,
    /// The followers run it (policy mode); in teleop it is only imagined.
    pub executing: bool,
}

impl ChunkView {
    pub fn horizon_s(&self) -> f64 {
        self.actions.len() as f64 * self.period_s
    }

    /// Steps already executed at `now_s` (the followers run the chunk open loop).
    pub fn executed_steps(&self, now_s: f64) -> usize {
        if self.period_s <= 0.0 || !self.executing {
            return 0;
        }
        (((now_s - self.observation_s) / self.period_s).floor().max(0.0) as usize).min(self.actions.len())
    }
}

/// An imagination and what then really happened, frame for frame, with
/// each imagined frame's PSNR against the real one and the floor's (the
/// observed frame held still); NaN until the scores arrive.
#[derive(Debug, Clone)]
pub struct Compared {
    pub imagined: ImaginedFrames,
    pub real: ImaginedFrames,
    pub imagined_db: Vec<f64>,
    pub floor_db: Vec<f64>,
}

/// Decoded imagined future frames, RGB8.
#[derive(Debug, Clone, Default)]
pub struct ImaginedFrames {
    pub observation_s: f64,
    pub frame_period_s: f64,
    pub width: usize,
    pub height: usize,
    pub frames: Vec<Vec<u8>>,
    pub version: u64,
}

impl ImaginedFrames {
    /// Frame `i` shows the scene at `observation_s + (i + 1) · frame_period_s`
    /// (the observed frame itself is not among them).
    pub fn frame_time(&self, i: usize) -> f64 {
        (i + 1) as f64 * self.frame_period_s
    }

    /// The frame nearest to `t` seconds after the observation.
    pub fn frame_at(&self, t: f64) -> Option<usize> {
        if self.frames.is_empty() || self.frame_period_s <= 0.0 || t < 0.0 {
            return None;
        }
        let i = ((t / self.frame_period_s).round() as usize).saturating_sub(1);
        Some(i.min(self.frames.len() - 1))
    }
}

/// One stream as the window hears it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamStatus {
    pub rate_hz: f64,
    pub drops: u64,
    /// Publish → receive, µs.
    pub latency_p50_us: f64,
}

/// A node as the supervisor sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeStatus {
    pub name: String,
    pub kind: String,
    pub running: bool,
    pub restarts: u32,
    /// How it last ended ("exit code 1", "killed by SIGKILL"), if it did.
    pub exit: Option<String>,
    pub last_lines: Vec<String>,
}

/// What the run tells the window besides the bus: node states, and when
/// the window must close.
pub trait RunView: Send + Sync {
    fn nodes(&self) -> Vec<NodeStatus>;
    /// The run is ending (duration, signal, lost node): close the window.
    fn stopping(&self) -> bool;
}

/// Everything one frame of the window draws.
#[derive(Debug, Default)]
pub struct Model {
    pub setup: String,
    /// Seconds since the run started, at the last poll.
    pub now_s: f64,
    pub mode: Option<(Mode, String)>,
    pub cameras: Vec<CameraView>,
    pub arms: Vec<ArmView>,
    /// `None`: the setup has no policy.
    pub policy: Option<PolicyView>,
    /// `None`: the run does not record.
    pub recorder: Option<Option<RecorderStatus>>,
    pub streams: BTreeMap<String, StreamStatus>,
    pub nodes: Vec<NodeStatus>,
}

/// The policy's side of the window.
#[derive(Debug, Default)]
pub struct PolicyView {
    pub chunk: Option<ChunkView>,
    pub chunks: u64,
    pub imagined: Option<ImaginedFrames>,
    /// The newest imagination whose future has happened, beside the real frames.
    pub compared: Option<Compared>,
    /// Per follower, in action order: its name and its joints' names (the
    /// chunk is drawn one plot per arm).
    pub arms: Vec<(String, Vec<String>)>,
    /// The policy decodes imagination (it has a tokenizer).
    pub has_tokenizer: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn executed_steps_follow_the_clock() {
        let mut c = ChunkView {
            observation_s: 10.0,
            period_s: 0.02,
            actions: vec![vec![0.0]; 50],
            latency_ms: 0.0,
            executing: true,
        };
        assert_eq!(c.executed_steps(9.0), 0);
        assert_eq!(c.executed_steps(10.0), 0);
        assert_eq!(c.executed_steps(10.101), 5);
        assert_eq!(c.executed_steps(20.0), 50);
        assert!((c.horizon_s() - 1.0).abs() < 1e-12);
        c.executing = false;
        assert_eq!(c.executed_steps(20.0), 0, "an imagined-only chunk is never executed");
    }

    #[test]
    fn the_cursor_picks_the_nearest_imagined_frame() {
        let f = ImaginedFrames { frame_period_s: 0.1, frames: vec![vec![]; 3], ..Default::default() };
        assert_eq!(f.frame_at(0.0), Some(0));
        assert_eq!(f.frame_at(0.14), Some(0));
        assert_eq!(f.frame_at(0.16), Some(1));
        assert_eq!(f.frame_at(0.31), Some(2));
        assert_eq!(f.frame_at(5.0), Some(2));
        assert_eq!(f.frame_at(-0.3), None);
        assert!((f.frame_time(2) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn joint_history_keeps_the_last_seconds() {
        let mut t = JointTrace::default();
        for i in 0..=200 {
            t.push(i as f64 * 0.1, &[i as f32, 0.0], 0);
        }
        let first = t.samples.front().unwrap().0;
        assert!((first - (20.0 - HISTORY_S)).abs() < 1e-9, "{first}");
        assert_eq!(t.latest(), Some(&[200.0f32, 0.0][..]));
        assert_eq!(t.joint(0).last(), Some(&[20.0, 200.0]));
    }

    #[test]
    fn a_short_frame_is_ignored() {
        let mut c = CameraView::new("top");
        c.set_frame(4, 2, &[0u8; 10], 0.0);
        assert!(c.pending.is_none());
        c.set_frame(4, 2, &[7u8; 24], 1.5);
        assert_eq!((c.frames, c.width, c.height), (1, 4, 2));
        assert_eq!(c.pending.as_ref().unwrap().pixels[0], egui::Color32::from_rgb(7, 7, 7));
    }
}
