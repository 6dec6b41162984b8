//! Bus message types. Every type is `#[repr(C)]`, fixed-size and free of
//! pointers so that iceoryx2 can hand it between processes in place.
//! Variable-size payloads (camera frames, imagined frames) travel as `[u8]`
//! slices with one of the headers below as iceoryx2's user header.

use iceoryx2::prelude::ZeroCopySend;

pub use crate::bridge_status::BridgeStatus;

/// Joints an arm message can carry (ALOHA has 7 per arm, Piper 7, OpenArm 8).
pub const MAX_JOINTS: usize = 16;
/// Longest action chunk (ALOHA uses 100).
pub const MAX_HORIZON: usize = 128;
/// Widest action (ALOHA: 14 = 2 arms × (6 joints + gripper)).
pub const MAX_ACTION_DIM: usize = 16;

/// Stamp carried by every message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::Header")]
pub struct Header {
    /// When the content was measured (sensor capture, state read), monotonic ns.
    pub timestamp_ns: u64,
    /// When the bus sent it, monotonic ns; set by the publisher.
    pub publish_ns: u64,
    /// Per publisher, counting from 0; gaps are drops. Set by the publisher.
    pub sequence: u64,
}

/// Implemented by every fixed-size message, so the bus can stamp it.
pub trait Message: Copy + core::fmt::Debug + ZeroCopySend + 'static {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! impl_message {
    ($($t:ty),* $(,)?) => {$(
        impl Message for $t {
            fn header(&self) -> &Header { &self.header }
            fn header_mut(&mut self) -> &mut Header { &mut self.header }
        }
    )*};
}

/// Bits of [`ArmState::flags`] and [`ArmCommand::flags`].
pub mod arm_flags {
    /// Command: hold the current position. State: the arm is holding.
    pub const HOLD: u32 = 1 << 0;
    /// Command: emergency stop. State: the arm is e-stopped (latched).
    pub const ESTOP: u32 = 1 << 1;
    /// State: a command was clamped to the joint limits or the step limit.
    pub const CLAMPED: u32 = 1 << 2;
    /// State: no fresh command arrived in time; the watchdog holds the arm.
    pub const WATCHDOG: u32 = 1 << 3;
    /// State: the arm is enabled (motors powered).
    pub const ENABLED: u32 = 1 << 4;
    /// State: the device has a fault (stopped answering, bus error, a fault
    /// it reports); the arm holds and the reading may be stale.
    pub const FAULT: u32 = 1 << 5;
}

/// What an arm measured.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::ArmState")]
pub struct ArmState {
    pub header: Header,
    pub joint_count: u32,
    /// [`arm_flags`] bits.
    pub flags: u32,
    /// rad (grippers: normalised 0 closed … 1 open).
    pub position: [f32; MAX_JOINTS],
    pub velocity: [f32; MAX_JOINTS],
    pub effort: [f32; MAX_JOINTS],
}

/// What an arm is told to do.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::ArmCommand")]
pub struct ArmCommand {
    pub header: Header,
    pub joint_count: u32,
    /// [`arm_flags`] bits (`HOLD`, `ESTOP`).
    pub flags: u32,
    pub position: [f32; MAX_JOINTS],
    /// Feed-forward velocity, rad/s.
    pub velocity: [f32; MAX_JOINTS],
    /// Feed-forward effort, N·m.
    pub effort: [f32; MAX_JOINTS],
}

impl ArmState {
    pub fn new(positions: &[f32]) -> Self {
        let mut s = Self {
            header: Header::default(),
            joint_count: positions.len().min(MAX_JOINTS) as u32,
            flags: 0,
            position: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            effort: [0.0; MAX_JOINTS],
        };
        s.position[..s.joint_count as usize].copy_from_slice(&positions[..s.joint_count as usize]);
        s
    }

    pub fn positions(&self) -> &[f32] {
        &self.position[..self.joint_count as usize]
    }

    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }
}

impl ArmCommand {
    pub fn position_target(positions: &[f32]) -> Self {
        let n = positions.len().min(MAX_JOINTS);
        let mut c = Self {
            header: Header::default(),
            joint_count: n as u32,
            flags: 0,
            position: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            effort: [0.0; MAX_JOINTS],
        };
        c.position[..n].copy_from_slice(&positions[..n]);
        c
    }

    /// A command that tells the arm to hold where it is.
    pub fn hold() -> Self {
        let mut c = Self::position_target(&[]);
        c.flags = arm_flags::HOLD;
        c
    }

    pub fn positions(&self) -> &[f32] {
        &self.position[..self.joint_count as usize]
    }

    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }
}

/// Pixel layouts of frame payloads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::PixelFormat")]
pub enum PixelFormat {
    /// 3 bytes per pixel, R G B, rows top to bottom.
    Rgb8 = 1,
    /// 1 byte per pixel.
    Gray8 = 2,
    /// 2 bytes per pixel, little-endian u16: depth in millimetres (0: none).
    Depth16 = 3,
}

impl PixelFormat {
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 => 3,
            PixelFormat::Gray8 => 1,
            PixelFormat::Depth16 => 2,
        }
    }
}

/// User header of a camera frame; the pixels are the sample's `[u8]` payload.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::FrameHeader")]
pub struct FrameHeader {
    pub header: Header,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Bytes per row.
    pub stride: u32,
}

impl Default for FrameHeader {
    fn default() -> Self {
        Self { header: Header::default(), width: 0, height: 0, format: PixelFormat::Rgb8, stride: 0 }
    }
}

impl FrameHeader {
    pub fn new(width: u32, height: u32, format: PixelFormat) -> Self {
        Self { header: Header::default(), width, height, format, stride: width * format.bytes_per_pixel() as u32 }
    }

    pub fn payload_len(&self) -> usize {
        self.stride as usize * self.height as usize
    }
}

/// A chunk of future joint targets predicted by the policy.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::ActionChunk")]
pub struct ActionChunk {
    pub header: Header,
    /// Timestamp of the observation (frame + state) this chunk answers.
    pub observation_ns: u64,
    /// Time between consecutive actions, ns (20 ms at ALOHA's 50 Hz).
    pub period_ns: u64,
    pub horizon: u32,
    pub action_dim: u32,
    /// 1 when the followers execute this chunk; 0 when it was only imagined
    /// (teleop or hold: the policy shows what it would do).
    pub executing: u32,
    /// Row `k` is the target for `observation_ns + k·period_ns`.
    pub actions: [[f32; MAX_ACTION_DIM]; MAX_HORIZON],
}

impl ActionChunk {
    /// The `horizon` rows of `action_dim` values that are in use.
    pub fn rows(&self) -> Vec<Vec<f32>> {
        let rows = (self.horizon as usize).min(MAX_HORIZON);
        let dim = (self.action_dim as usize).min(MAX_ACTION_DIM);
        self.actions[..rows].iter().map(|r| r[..dim].to_vec()).collect()
    }
}

impl Default for ActionChunk {
    fn default() -> Self {
        Self {
            header: Header::default(),
            observation_ns: 0,
            period_ns: 0,
            horizon: 0,
            action_dim: 0,
            executing: 0,
            actions: [[0.0; MAX_ACTION_DIM]; MAX_HORIZON],
        }
    }
}

/// User header of the policy's decoded imagined frames; the payload holds
/// `frames` images of `height × width` one after the other.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::ImaginedHeader")]
pub struct ImaginedHeader {
    pub header: Header,
    /// The observation the imagination starts from.
    pub observation_ns: u64,
    /// Time between imagined frames, ns (5 control steps in ALOHA).
    pub frame_period_ns: u64,
    pub frames: u32,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
}

impl Default for ImaginedHeader {
    fn default() -> Self {
        Self {
            header: Header::default(),
            observation_ns: 0,
            frame_period_ns: 0,
            frames: 0,
            width: 0,
            height: 0,
            format: PixelFormat::Rgb8,
        }
    }
}

/// Who drives the followers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::Mode")]
pub enum Mode {
    /// Followers track the leaders.
    Teleop = 1,
    /// Followers execute the policy's action chunks.
    Policy = 2,
    /// Followers hold their position.
    Hold = 3,
    /// Emergency stop: latched until an operator clears it.
    EStop = 4,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Teleop => "teleop",
            Mode::Policy => "policy",
            Mode::Hold => "hold",
            Mode::EStop => "estop",
        }
    }
}

/// A change of control mode, with a short human-readable reason.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::ControlMode")]
pub struct ControlMode {
    pub header: Header,
    pub mode: Mode,
    reason_len: u32,
    reason: [u8; 96],
}

impl ControlMode {
    pub fn new(mode: Mode, reason: &str) -> Self {
        let mut bytes = [0u8; 96];
        // Cut at a char boundary so the reason stays valid UTF-8.
        let mut n = reason.len().min(bytes.len());
        while !reason.is_char_boundary(n) {
            n -= 1;
        }
        bytes[..n].copy_from_slice(&reason.as_bytes()[..n]);
        Self { header: Header::default(), mode, reason_len: n as u32, reason: bytes }
    }

    pub fn reason(&self) -> &str {
        let n = (self.reason_len as usize).min(self.reason.len());
        core::str::from_utf8(&self.reason[..n]).unwrap_or("")
    }
}

/// Tells the sim to start an episode (reset the scene to `seed`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::Episode")]
pub struct Episode {
    pub header: Header,
    pub index: u32,
    pub seed: u32,
}

/// The sim's state after each control step.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::SimStatus")]
pub struct SimStatus {
    pub header: Header,
    /// The episode being played (`u32::MAX` before the first).
    pub episode: u32,
    pub seed: u32,
    /// Commanded control steps taken in this episode.
    pub step: u32,
    /// Task reward now (0–4) and the highest so far this episode.
    pub reward: u32,
    pub max_reward: u32,
    /// 1 once the reward has reached 4 this episode.
    pub success: u32,
    /// Simulated time / wall time since the episode started.
    pub realtime_factor: f32,
}

/// What the recorder is doing (`recorder/status`, a few times a second).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::RecorderStatus")]
pub struct RecorderStatus {
    pub header: Header,
    /// [`recorder_state`] value.
    pub state: u32,
    /// The episode being recorded (or last recorded).
    pub episode: u32,
    /// Frames in the episode so far.
    pub frames: u32,
    /// Episodes saved in this run.
    pub saved: u32,
    /// Seconds left of the episode or of the reset.
    pub remaining_s: f32,
    /// How long saving the last episode took after it stopped, s.
    pub last_save_s: f32,
}

pub mod recorder_state {
    pub const RECORDING: u32 = 1;
    pub const RESETTING: u32 = 2;
    /// Every episode asked for is saved.
    pub const DONE: u32 = 3;
    /// Recording stopped on an error (full disk, …); saved episodes are intact.
    pub const FAILED: u32 = 4;
}

/// An operator's recording command (`recorder/control`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::RecorderControl")]
pub struct RecorderControl {
    pub header: Header,
    /// [`recorder_command`] value.
    pub command: u32,
    /// `SET_TASK`: the task text, UTF-8, `task_len` bytes.
    pub task_len: u32,
    pub task: [u8; 256],
}

impl RecorderControl {
    pub fn new(command: u32) -> Self {
        Self { header: Header::default(), command, task_len: 0, task: [0; 256] }
    }

    /// A `SET_TASK` command; text beyond 256 bytes is cut at a character boundary.
    pub fn set_task(text: &str) -> Self {
        let mut end = text.len().min(256);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut c = Self::new(recorder_command::SET_TASK);
        c.task[..end].copy_from_slice(&text.as_bytes()[..end]);
        c.task_len = end as u32;
        c
    }

    pub fn task_text(&self) -> &str {
        std::str::from_utf8(&self.task[..(self.task_len as usize).min(256)]).unwrap_or("")
    }
}

pub mod recorder_command {
    /// End this episode now, save it, go on.
    pub const NEXT: u32 = 1;
    /// Throw this episode away and record it again.
    pub const RERECORD: u32 = 2;
    /// Throw this episode away and stop recording.
    pub const DISCARD: u32 = 3;
    /// Save this episode and stop recording.
    pub const STOP: u32 = 4;
    /// The task text of the episodes from the next one on.
    pub const SET_TASK: u32 = 5;
}

/// Most imagined frames one [`ImaginationScore`] carries (ALOHA's preset imagines 8).
pub const MAX_IMAGINED: usize = 16;

/// One imagination's PSNR per horizon frame (dB), as it travels on the bus
/// and into the `.rrd`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImaginationScores {
    pub imagined_db: Vec<f64>,
    /// Empty without a tokenizer reconstruction.
    pub ceiling_db: Vec<f64>,
    pub floor_db: Vec<f64>,
    /// None where nothing moved.
    pub imagined_moving_db: Vec<Option<f64>>,
    pub ceiling_moving_db: Vec<Option<f64>>,
    pub floor_moving_db: Vec<Option<f64>>,
}

impl ImaginationScores {
    pub fn frames(&self) -> usize {
        self.imagined_db.len()
    }
}

/// How one imagination compared with what then happened, per horizon
/// frame `i` (at `observation + (i + 1) · frame_period`): PSNR in dB of the
/// imagined frame, of the tokenizer's reconstruction of the real frame (the
/// ceiling) and of the observed frame held still (the floor), over all
/// pixels and over the moving ones. NaN: not measured (no reconstruction,
/// or nothing moved). The real frames travel on `policy/imagination_real`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::ImaginationScore")]
pub struct ImaginationScore {
    pub header: Header,
    /// The imagination's observation (as in its [`ImaginedHeader`]).
    pub observation_ns: u64,
    pub frame_period_ns: u64,
    pub frames: u32,
    pub imagined_db: [f32; MAX_IMAGINED],
    pub ceiling_db: [f32; MAX_IMAGINED],
    pub floor_db: [f32; MAX_IMAGINED],
    pub imagined_moving_db: [f32; MAX_IMAGINED],
    pub ceiling_moving_db: [f32; MAX_IMAGINED],
    pub floor_moving_db: [f32; MAX_IMAGINED],
}

impl ImaginationScore {
    pub fn new(observation_ns: u64, frame_period_ns: u64, s: &ImaginationScores) -> Self {
        // Unmeasured slots (past `frames`, no reconstruction, nothing moving) are NaN.
        fn slots(values: impl Iterator<Item = Option<f64>>) -> [f32; MAX_IMAGINED] {
            let mut out = [f32::NAN; MAX_IMAGINED];
            for (slot, v) in out.iter_mut().zip(values) {
                *slot = v.map_or(f32::NAN, |v| v as f32);
            }
            out
        }
        let whole = |v: &[f64]| slots(v.iter().map(|x| Some(*x)));
        let moving = |v: &[Option<f64>]| slots(v.iter().copied());
        Self {
            header: Header { timestamp_ns: observation_ns, ..Default::default() },
            observation_ns,
            frame_period_ns,
            frames: s.frames().min(MAX_IMAGINED) as u32,
            imagined_db: whole(&s.imagined_db),
            ceiling_db: whole(&s.ceiling_db),
            floor_db: whole(&s.floor_db),
            imagined_moving_db: moving(&s.imagined_moving_db),
            ceiling_moving_db: moving(&s.ceiling_moving_db),
            floor_moving_db: moving(&s.floor_moving_db),
        }
    }

    /// Back to per-frame values (NaN → None; an all-NaN ceiling → empty).
    pub fn scores(&self) -> ImaginationScores {
        let n = (self.frames as usize).min(MAX_IMAGINED);
        let opt = |v: &[f32; MAX_IMAGINED]| -> Vec<Option<f64>> {
            v[..n].iter().map(|x| (!x.is_nan()).then_some(*x as f64)).collect()
        };
        let whole = |v: &[f32; MAX_IMAGINED]| -> Vec<f64> { v[..n].iter().map(|x| *x as f64).collect() };
        let ceiling: Vec<f64> = match self.ceiling_db[..n].iter().all(|x| x.is_nan()) {
            true => Vec::new(),
            false => whole(&self.ceiling_db),
        };
        let ceiling_moving = if ceiling.is_empty() { Vec::new() } else { opt(&self.ceiling_moving_db) };
        ImaginationScores {
            imagined_db: whole(&self.imagined_db),
            ceiling_db: ceiling,
            floor_db: whole(&self.floor_db),
            imagined_moving_db: opt(&self.imagined_moving_db),
            ceiling_moving_db: ceiling_moving,
            floor_moving_db: opt(&self.floor_moving_db),
        }
    }
}

impl_message!(
    ImaginationScore,
    ArmState,
    ArmCommand,
    ActionChunk,
    ControlMode,
    FrameHeader,
    ImaginedHeader,
    Episode,
    SimStatus,
    RecorderStatus,
    RecorderControl
);

#[cfg(test)]
#[path = "msg_tests.rs"]
mod tests;
