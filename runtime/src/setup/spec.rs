//! The tables of a setup file, one struct per kind of node.

use std::path::PathBuf;

use serde::Deserialize;
use toml::Spanned;

use super::buses::{CanSpec, DamiaoMotorSpec, PiperMitSpec, ServoBusSpec, ServoMotorSpec};

/// What the launcher does when a node's process dies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Start it again, up to `max_restarts` times within `restart_window_s`.
    #[default]
    OnFailure,
    /// Stop the whole run.
    Never,
}

pub(super) fn default_max_restarts() -> u32 {
    3
}

/// The window `max_restarts` counts over, s.
pub(super) fn default_restart_window_s() -> f64 {
    60.0
}

/// What a follower does on a device fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum OnFault {
    #[default]
    Hold,
    /// Limp: only for an arm that rests safely without torque (or a jig).
    TorqueOff,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArmDriver {
    /// Joint-space stand-in: first-order tracking of commands within limits.
    Standin,
    /// AgileX Piper follower over CAN (6 joints + gripper in m).
    Piper,
    /// Damiao motors in MIT mode over CAN (OpenArm-style), one per joint.
    Damiao,
    /// Dynamixel X-series servos on Protocol 2.0 (ALOHA's ViperX, Koch), one per joint.
    Dynamixel,
    /// Feetech STS servos (SO-100/SO-101), one per joint.
    Feetech,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    pub name: Spanned<String>,
    pub driver: ArmDriver,
    /// Lower joint limits, rad; one entry per joint. Piper: the vendor's
    /// when absent. A calibration file's limits take precedence.
    #[serde(default)]
    pub lower: Vec<f32>,
    /// Upper joint limits, rad.
    #[serde(default)]
    pub upper: Vec<f32>,
    /// The arm's own id (serial number, label), which its calibration is
    /// stored under; the arm's name when absent.
    #[serde(default)]
    pub id: Option<String>,
    /// CAN arms: the bus.
    #[serde(default)]
    pub can: Option<CanSpec>,
    /// Damiao arms: the motors, in joint order.
    #[serde(default)]
    pub motors: Vec<DamiaoMotorSpec>,
    /// Piper followers: drive the joints through their drivers' MIT loops
    /// (0x15A–0x15F) with these gains instead of the controller's MOVE J.
    #[serde(default)]
    pub mit: Option<PiperMitSpec>,
    /// Servo arms (`dynamixel`, `feetech`): the bus.
    #[serde(default)]
    pub servo: Option<ServoBusSpec>,
    /// Servo arms: the motors, in joint order.
    #[serde(default)]
    pub servos: Vec<ServoMotorSpec>,
    /// Start position; the middle of the limits when absent.
    #[serde(default)]
    pub initial: Option<Vec<f32>>,
    /// Largest change of a joint target per command, rad.
    #[serde(default = "default_max_step")]
    pub max_step: f32,
    /// Time constant of the stand-in's first-order tracking, s.
    #[serde(default = "default_time_constant")]
    pub time_constant_s: f32,
    /// Control periods without a fresh command before the arm holds.
    #[serde(default = "default_watchdog_periods")]
    pub watchdog_periods: u32,
    /// On a device fault: `hold` where it is (the motors keep their last
    /// goal), or `torque-off` on every motor that still answers, back on
    /// where the arm then is once the fault clears.
    #[serde(default)]
    pub on_fault: OnFault,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
}

fn default_max_step() -> f32 {
    0.1
}
fn default_time_constant() -> f32 {
    0.05
}
fn default_watchdog_periods() -> u32 {
    3
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LeaderDriver {
    /// A scripted operator moving every joint in smooth, phase-shifted waves.
    Waves,
    /// The scripted ALOHA operator: plans each episode of the sim's task in
    /// end-effector space and plays the resulting joints (two leader arms).
    Scripted,
    /// An AgileX Piper set to teaching input, over CAN.
    Piper,
    /// Dynamixel servos with torque off, moved by hand (ALOHA's WidowX, Koch, GELLO).
    Dynamixel,
    /// Feetech servos with torque off (SO-100/SO-101 leader).
    Feetech,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderSpec {
    pub name: Spanned<String>,
    pub driver: LeaderDriver,
    /// `waves`: joint limits, rad.
    #[serde(default)]
    pub lower: Vec<f32>,
    #[serde(default)]
    pub upper: Vec<f32>,
    /// `scripted`: the leader arms it publishes, left then right.
    #[serde(default)]
    pub arms: Vec<Spanned<String>>,
    /// `piper`: the bus; with `simulate`, the waves below move the
    /// simulated arm as an operator would.
    #[serde(default)]
    pub can: Option<CanSpec>,
    /// `piper`, `dynamixel`, `feetech`: the arm's id for its calibration; the name when absent.
    #[serde(default)]
    pub id: Option<String>,
    /// `dynamixel`, `feetech`: the bus; with `simulate`, the waves below
    /// move the simulated motors as an operator would.
    #[serde(default)]
    pub servo: Option<ServoBusSpec>,
    /// `dynamixel`, `feetech`: the motors, in joint order.
    #[serde(default)]
    pub servos: Vec<ServoMotorSpec>,
    /// Period of the waves, s.
    #[serde(default = "default_wave_period")]
    pub period_s: f32,
    /// Fraction of each joint's half-range the waves cover (0–1).
    #[serde(default = "default_amplitude")]
    pub amplitude: f32,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
}

fn default_wave_period() -> f32 {
    4.0
}
fn default_amplitude() -> f32 {
    0.5
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraDriver {
    /// Moving colour bars with the frame number drawn in.
    TestPattern,
    /// Any FFmpeg input through PyAV: a file (looped, at its own rate), a
    /// stream URL, or a capture device with `input_format`.
    Video,
    /// A V4L2 (UVC) webcam read natively: the driver's capture timestamps,
    /// MJPEG or YUYV decoded into the frame slice.
    V4l2,
    /// An Intel RealSense through pyrealsense2, by `serial` (or a
    /// librealsense recording as `source`): colour, and with `depth = true`
    /// depth aligned to it on `<name>_depth`.
    Realsense,
}

/// What a `v4l2` camera streams.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum V4l2Format {
    /// Compressed: what UVC webcams give at 640×480 and above at 30 fps over USB 2.
    #[default]
    Mjpeg,
    /// Uncompressed 4:2:2.
    Yuyv,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub name: Spanned<String>,
    pub driver: CameraDriver,
    #[serde(default = "default_width")]
    pub width: u32,
    #[serde(default = "default_height")]
    pub height: u32,
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// `video`: a file (relative to the setup file), a URL, or a device;
    /// `v4l2`: the device (`/dev/v4l/by-id/…` stays the same across reboots);
    /// `realsense`: a librealsense recording (`.db3`, `.bag`) played as the device.
    #[serde(default)]
    pub source: Option<String>,
    /// `realsense`: the device's serial number (`foresight camera list`).
    #[serde(default)]
    pub serial: Option<String>,
    /// `realsense`: also publish depth aligned to colour (u16 mm) as the
    /// stream `<name>_depth`.
    #[serde(default)]
    pub depth: bool,
    /// `v4l2`: `mjpeg` (default) or `yuyv`.
    #[serde(default)]
    pub pixel_format: Option<V4l2Format>,
    /// `v4l2`: controls by `v4l2-ctl --list-ctrls`'s names, e.g.
    /// `{ auto_exposure = 1, exposure_time_absolute = 157 }` (automatic
    /// modes are set first).
    #[serde(default)]
    pub controls: std::collections::BTreeMap<String, i64>,
    /// `video`: FFmpeg's input format (`v4l2`, `lavfi`, …); absent: guessed.
    #[serde(default)]
    pub input_format: Option<String>,
    /// `video`: FFmpeg input options (`video_size = "640x480"`, `framerate = "30"`, …).
    #[serde(default)]
    pub input_options: std::collections::BTreeMap<String, String>,
    /// `video`, `realsense`: start a file or recording over at its end (else
    /// the camera stops there).
    #[serde(default = "default_true")]
    pub looped: bool,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
}

fn default_width() -> u32 {
    640
}
fn default_height() -> u32 {
    480
}
fn default_fps() -> f64 {
    30.0
}
fn default_true() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopPair {
    pub leader: Spanned<String>,
    pub follower: Spanned<String>,
    /// Maps the leader's gripper range onto the follower's (different
    /// grippers, or a leader handle that closes further).
    #[serde(default)]
    pub gripper: Option<GripperMap>,
}

/// A linear map of one joint from the leader's range to the follower's.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperMap {
    pub joint: usize,
    /// Leader [closed, open].
    pub leader: [f32; 2],
    /// Follower [closed, open].
    pub follower: [f32; 2],
}

impl GripperMap {
    pub fn apply(&self, q: &mut [f32]) {
        let Some(v) = q.get_mut(self.joint) else { return };
        let t = (*v - self.leader[0]) / (self.leader[1] - self.leader[0]);
        *v = self.follower[0] + t.clamp(0.0, 1.0) * (self.follower[1] - self.follower[0]);
    }
}

/// What a headless run must achieve to exit 0.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Checks {
    /// A stream silent for longer than this has stalled, ms.
    pub stall_ms: u64,
    /// Camera frames that may be lost in a run.
    pub max_camera_drops: u64,
    /// Largest |leader − follower| per joint after settling, rad.
    pub max_tracking_error: f32,
    /// Time after start (and after each hold) before tracking is checked, s.
    pub settle_s: f64,
}

impl Default for Checks {
    fn default() -> Self {
        Self { stall_ms: 500, max_camera_drops: 0, max_tracking_error: 0.2, settle_s: 2.0 }
    }
}

/// What goes into a run's `.rrd` recording.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RrdOptions {
    /// Cameras whose frames are logged; all when absent.
    pub cameras: Option<Vec<Spanned<String>>>,
    /// Frames per second logged per camera (raw RGB is large).
    pub image_hz: f64,
}

impl Default for RrdOptions {
    fn default() -> Self {
        Self { cameras: None, image_hz: 5.0 }
    }
}

/// The tasks of the ALOHA simulation benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlohaTask {
    /// The right arm picks up a cube and hands it to the left arm.
    TransferCube,
    /// Each arm picks up one part; the peg goes into the socket in mid-air.
    Insertion,
}

impl AlohaTask {
    pub fn as_str(self) -> &'static str {
        match self {
            AlohaTask::TransferCube => "transfer-cube",
            AlohaTask::Insertion => "insertion",
        }
    }

    /// The task as an instruction (a dataset's task text).
    pub fn description(self) -> &'static str {
        match self {
            AlohaTask::TransferCube => "pick up the cube with the right arm and hand it to the left arm",
            AlohaTask::Insertion => "pick up the peg and the socket and insert the peg into the socket",
        }
    }
}

/// The simulated ALOHA world: one process holding both follower arms and
/// the cameras of the scene.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSpec {
    pub name: Spanned<String>,
    pub task: AlohaTask,
    /// Names of the two follower arms, left then right.
    pub arms: Vec<Spanned<String>>,
    #[serde(default)]
    pub camera: Option<SimCameraSpec>,
    /// Pace the physics to the wall clock; otherwise step as fast as
    /// commands (and rendering) allow.
    #[serde(default)]
    pub realtime: bool,
    /// Seed of the first episode; episode `i` uses `seed + i`.
    #[serde(default)]
    pub seed: u32,
    #[serde(default = "default_max_step")]
    pub max_step: f32,
    #[serde(default = "default_watchdog_periods")]
    pub watchdog_periods: u32,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
}

/// The sim's rendered camera.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimCameraSpec {
    /// Published as `camera/<name>/frame`; also the MuJoCo camera (`top`).
    pub name: Spanned<String>,
    #[serde(default = "default_width")]
    pub width: u32,
    #[serde(default = "default_height")]
    pub height: u32,
    /// Shadows look better and cost about 3× on a CPU renderer.
    #[serde(default)]
    pub shadows: bool,
    /// Render every this many control steps.
    #[serde(default = "default_every")]
    pub every: u32,
}

fn default_every() -> u32 {
    1
}

/// How `foresight run --record DIR` records (LeRobotDataset v3.0).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderSpec {
    /// Rows per second; a row per frame of the first camera when there are
    /// cameras (their measured capture times are the timestamps).
    pub fps: Option<u32>,
    /// Length of an episode, s (an operator's "next" ends it sooner).
    pub episode_s: f64,
    /// Time between episodes to reset the scene, s.
    pub reset_s: f64,
    /// The task text stored with each episode.
    pub task: String,
    /// Cameras recorded, in this order; all when absent.
    pub cameras: Option<Vec<Spanned<String>>>,
    /// `robot_type` in info.json; absent: what the followers are
    /// (`aloha` for the ALOHA sim or two ViperX arms, `piper`, …).
    pub robot_type: Option<String>,
    /// x264 preset and quality (lower crf: larger files, better frames).
    pub preset: String,
    pub crf: u32,
    /// An episode in which a camera stopped delivering: `mark` keeps it
    /// with its stale rows counted (`foresight/stale_camera_frames`),
    /// `discard` throws it away.
    pub camera_loss: CameraLoss,
    pub restart: Restart,
    pub max_restarts: u32,
    pub restart_window_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CameraLoss {
    #[default]
    Mark,
    Discard,
}

impl Default for RecorderSpec {
    fn default() -> Self {
        Self {
            fps: None,
            episode_s: 20.0,
            reset_s: 3.0,
            task: "teleoperated demonstration".into(),
            cameras: None,
            robot_type: None,
            preset: "ultrafast".into(),
            crf: 23,
            camera_loss: CameraLoss::Mark,
            // The writer repairs what a killed recorder left and appends:
            // a restarted recorder goes on with the next episode.
            restart: Restart::OnFailure,
            max_restarts: default_max_restarts(),
            restart_window_s: default_restart_window_s(),
        }
    }
}

/// What `--record` asked for, carried to the recorder node.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordOptions {
    pub dir: std::path::PathBuf,
    /// Stop after this many saved episodes (None: until the run ends).
    pub episodes: Option<u32>,
}

/// The policy node: `[policy]` in a setup, or `foresight run --policy DIR`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// Checkpoint directory (relative to the setup file); see `foresight_core::policy::checkpoint`.
    /// Not needed with `remote`.
    #[serde(default)]
    pub checkpoint: PathBuf,
    /// The policy runs on another host, reached through this `[[bridge]]`:
    /// no policy node starts here; its chunks and imagined frames arrive
    /// over the bridge, and a lost link holds the followers.
    #[serde(default)]
    pub remote: Option<String>,
    /// Start the run in policy mode instead of teleop.
    #[serde(default)]
    pub start: bool,
    /// Rate of `imagine` (actions and future video codes), Hz; 0 turns it off.
    #[serde(default = "default_imagine_hz")]
    pub imagine_hz: f64,
    /// Start the next chunk's inference when this many actions of the
    /// current one remain; absent: measured from the inference latency.
    #[serde(default)]
    pub prefetch_actions: Option<usize>,
    /// Open loop: execute this many actions of each chunk, then ask for the
    /// next; absent: the whole chunk (the paper).
    #[serde(default)]
    pub execute_actions: Option<usize>,
    /// ACT's temporal ensembling instead of open loop: a chunk every step,
    /// their actions for a step averaged with weights `exp(-k·i)`, oldest
    /// first (ACT: k = 0.01).
    #[serde(default)]
    pub temporal_ensemble: Option<f64>,
    /// Number format of the decoder's products at inference, `"f32"` or
    /// `"bf16"` (CPUs with AVX512-BF16); absent: the checkpoint's own.
    #[serde(default)]
    pub precision: Option<String>,
    /// Tokenizer checkpoint that decodes the imagined codes into frames
    /// (relative to the setup file); absent: `<checkpoint>/tokenizer` if it exists.
    #[serde(default)]
    pub tokenizer: Option<PathBuf>,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default)]
    pub max_restarts: u32,
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
}

fn default_imagine_hz() -> f64 {
    0.5
}

impl PolicySpec {
    /// How the node turns chunks into commands.
    pub fn execution(&self) -> crate::execution::Execution {
        match self.temporal_ensemble {
            Some(k) => crate::execution::Execution::TemporalEnsemble { k },
            None => crate::execution::Execution::OpenLoop { actions: self.execute_actions },
        }
    }

    /// A checkpoint with every other field at its default (what `--policy DIR`
    /// gives a setup without `[policy]`).
    pub fn new(checkpoint: PathBuf) -> Self {
        Self {
            checkpoint,
            remote: None,
            start: false,
            imagine_hz: default_imagine_hz(),
            prefetch_actions: None,
            execute_actions: None,
            temporal_ensemble: None,
            precision: None,
            tokenizer: None,
            restart: Restart::default(),
            max_restarts: 0,
            restart_window_s: default_restart_window_s(),
        }
    }
}
