//! The setup file: which arms, leaders and cameras a run has, how they are
//! paired, and what the run must achieve. One TOML file under
//! `assets/setups/`; every node process reads the same file.
//!
//! Errors name the file, the line and the field, so a typo is a one-line fix.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

mod bridge;
mod buses;
mod check;
mod spec;

pub use bridge::*;
pub use buses::*;
pub use spec::*;
use spec::{default_max_restarts, default_restart_window_s};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Setup {
    /// Names the run's bus (`foresight/<name>/…`); `[a-z0-9_-]`.
    pub name: Spanned<String>,
    /// Control rate of arms and leaders, Hz.
    #[serde(default = "default_control_hz")]
    pub control_hz: f64,
    /// After a node died and came back, the followers keep holding this long
    /// before teleop resumes (a restarted leader must not yank its follower), s.
    #[serde(default = "default_hold_after_restart")]
    pub hold_after_restart_s: f64,
    /// Follower arms (one process each).
    #[serde(default)]
    pub arm: Vec<ArmSpec>,
    /// Leader arms, or scripted operators standing in for them.
    #[serde(default)]
    pub leader: Vec<LeaderSpec>,
    #[serde(default)]
    pub camera: Vec<CameraSpec>,
    /// The simulated world (followers and cameras in one process), if any.
    #[serde(default)]
    pub sim: Option<SimSpec>,
    /// Which leader drives which follower in teleop.
    #[serde(default)]
    pub teleop: Vec<TeleopPair>,
    #[serde(default)]
    pub checks: Checks,
    #[serde(default)]
    pub rrd: RrdOptions,
    #[serde(default)]
    pub recorder: RecorderSpec,
    /// The policy that drives the followers in policy mode, if any.
    #[serde(default)]
    pub policy: Option<PolicySpec>,
    /// Links to other hosts (Zenoh).
    #[serde(default)]
    pub bridge: Vec<BridgeSpec>,
    /// This host serves another host's world: the arms, leaders, cameras,
    /// sim, pairs and control rate of that setup file (relative to this
    /// one), whose nodes run there, not here.
    #[serde(default)]
    pub world: Option<Spanned<PathBuf>>,
    /// What `world` brought in, once read.
    #[serde(skip)]
    pub served: Option<ServedWorld>,
    /// Set by `foresight run --record`; the recorder node only runs then.
    #[serde(skip)]
    pub record: Option<RecordOptions>,
    /// Where per-arm calibration files live (relative to this file); see
    /// [`Setup::calibration_dir`].
    #[serde(default)]
    pub calibration_dir: Option<PathBuf>,
    /// The file this setup was read from.
    #[serde(skip)]
    pub path: PathBuf,
}

fn default_control_hz() -> f64 {
    50.0
}

fn default_hold_after_restart() -> f64 {
    1.0
}

/// The kinds of node process the launcher starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    Arm,
    Leader,
    Camera,
    Sim,
    Recorder,
    Policy,
    Bridge,
}

impl NodeKind {
    pub const ALL: [NodeKind; 7] = [
        NodeKind::Arm,
        NodeKind::Leader,
        NodeKind::Camera,
        NodeKind::Sim,
        NodeKind::Recorder,
        NodeKind::Policy,
        NodeKind::Bridge,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            NodeKind::Arm => "arm",
            NodeKind::Leader => "leader",
            NodeKind::Camera => "camera",
            NodeKind::Sim => "sim",
            NodeKind::Recorder => "recorder",
            NodeKind::Policy => "policy",
            NodeKind::Bridge => "bridge",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

/// One process of a run, as the launcher sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeSpec {
    pub name: String,
    pub kind: NodeKind,
    pub restart: Restart,
    /// At most this many restarts within `restart_window_s`.
    pub max_restarts: u32,
    pub restart_window_s: f64,
}

/// A setup file that could not be used.
#[derive(Debug, Clone, PartialEq)]
pub struct SetupError {
    pub path: PathBuf,
    /// 1-based line and column, where known.
    pub line: Option<(usize, usize)>,
    pub message: String,
}

impl fmt::Display for SetupError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some((line, col)) => {
                write!(f, "{}:{line}:{col}: {}", self.path.display(), self.message)
            }
            None => write!(f, "{}: {}", self.path.display(), self.message),
        }
    }
}

impl std::error::Error for SetupError {}

/// 1-based (line, column) of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
    (line, col)
}

impl Setup {
    /// Reads and checks a setup file.
    pub fn load(path: &Path) -> Result<Setup, SetupError> {
        let text = std::fs::read_to_string(path).map_err(|e| SetupError {
            path: path.to_owned(),
            line: None,
            message: format!("cannot read the setup file: {e}"),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks setup text; `path` is only used in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Setup, SetupError> {
        let mut setup: Setup = toml::from_str(text).map_err(|e| SetupError {
            path: path.to_owned(),
            line: e.span().map(|s| line_col(text, s.start)),
            message: e.message().trim().to_string(),
        })?;
        setup.path = path.to_owned();
        setup.take_world(text)?;
        setup.fill_robot_defaults();
        setup.check(text)?;
        Ok(setup)
    }

    /// `world = FILE`: the world's arms, leaders, cameras, sim and pairs
    /// come from FILE; this file may not define its own.
    fn take_world(&mut self, text: &str) -> Result<(), SetupError> {
        let Some(world) = self.world.clone() else {
            return Ok(());
        };
        let at = |message: String| SetupError {
            path: self.path.clone(),
            line: Some(line_col(text, world.span().start)),
            message,
        };
        if !(self.arm.is_empty() && self.leader.is_empty() && self.camera.is_empty() && self.sim.is_none()) {
            return Err(at("a setup with `world` takes its arms, leaders, cameras and sim from there; \
                           remove them from this file"
                .into()));
        }
        let path = self.relative(world.get_ref());
        let w = Setup::load(&path).map_err(|e| at(format!("world: {e}")))?;
        if w.world.is_some() {
            return Err(at(format!("world {} itself serves another world", path.display())));
        }
        self.control_hz = w.control_hz;
        self.arm = w.arm;
        self.leader = w.leader;
        self.camera = w.camera;
        self.sim = w.sim;
        self.teleop = w.teleop;
        self.served = Some(ServedWorld { name: w.name.into_inner(), path });
        Ok(())
    }

    /// `p` resolved against this file's directory.
    pub fn relative(&self, p: &Path) -> PathBuf {
        self.path.parent().unwrap_or(Path::new(".")).join(p)
    }

    /// The world's name: the served setup's, else this one's.
    pub fn world_name(&self) -> &str {
        self.served.as_ref().map_or(self.name(), |w| w.name.as_str())
    }

    /// Whether the world's arms and cameras run on another host.
    pub fn serves_remote_world(&self) -> bool {
        self.served.is_some()
    }

    /// Arms of a known robot get its limits when the file gives none.
    fn fill_robot_defaults(&mut self) {
        for a in &mut self.arm {
            if a.driver == ArmDriver::Piper && a.lower.is_empty() && a.upper.is_empty() {
                a.lower = crate::robots::piper::LOWER.to_vec();
                a.upper = crate::robots::piper::UPPER.to_vec();
            }
        }
        for l in &mut self.leader {
            if l.driver == LeaderDriver::Piper && l.lower.is_empty() && l.upper.is_empty() {
                l.lower = crate::robots::piper::LOWER.to_vec();
                l.upper = crate::robots::piper::UPPER.to_vec();
            }
        }
    }

    /// The policy checkpoint directory, resolved against this file.
    pub fn policy_checkpoint(&self) -> Option<PathBuf> {
        let p = self.policy.as_ref().filter(|p| p.remote.is_none())?;
        Some(self.relative(&p.checkpoint))
    }

    /// The tokenizer that decodes the policy's imagined codes, if any.
    pub fn policy_tokenizer(&self) -> Option<PathBuf> {
        let p = self.policy.as_ref().filter(|p| p.remote.is_none())?;
        match &p.tokenizer {
            Some(t) => Some(self.relative(t)),
            None => Some(self.policy_checkpoint()?.join("tokenizer")).filter(|d| d.is_dir()),
        }
    }

    /// A `video` camera's source: a file resolved against this file; a URL
    /// or a device (with `input_format`) as written.
    pub fn camera_source(&self, c: &CameraSpec) -> Option<String> {
        let source = c.source.as_ref()?;
        if c.input_format.is_some() || source.contains("://") {
            return Some(source.clone());
        }
        Some(self.relative(Path::new(source)).display().to_string())
    }

    /// Where calibration files are read and written:
    /// `$FORESIGHT_CALIBRATION_DIR`, else the setup's `calibration_dir`
    /// (relative to the setup file), else `~/.config/foresight/calibration`.
    pub fn calibration_dir(&self) -> PathBuf {
        if let Some(dir) = std::env::var_os("FORESIGHT_CALIBRATION_DIR") {
            return PathBuf::from(dir);
        }
        if let Some(dir) = &self.calibration_dir {
            return self.relative(dir);
        }
        let config = std::env::var_os("XDG_CONFIG_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".config")))
            .unwrap_or_else(|| PathBuf::from("."));
        config.join("foresight").join("calibration")
    }

    pub fn name(&self) -> &str {
        self.name.get_ref()
    }

    /// Every process the launcher starts, in start order (cameras and arms
    /// before the leaders that drive them).
    pub fn nodes(&self) -> Vec<NodeSpec> {
        let node = |name: &str, kind, restart, max_restarts, restart_window_s| NodeSpec {
            name: name.to_string(),
            kind,
            restart,
            max_restarts,
            restart_window_s,
        };
        let mut v = Vec::new();
        let local = !self.serves_remote_world();
        for c in self.camera.iter().filter(|_| local) {
            v.push(node(c.name.get_ref(), NodeKind::Camera, c.restart, c.max_restarts, c.restart_window_s));
        }
        for a in self.arm.iter().filter(|_| local) {
            v.push(node(a.name.get_ref(), NodeKind::Arm, a.restart, a.max_restarts, a.restart_window_s));
        }
        if let Some(s) = self.sim.as_ref().filter(|_| local) {
            v.push(node(s.name.get_ref(), NodeKind::Sim, s.restart, s.max_restarts, s.restart_window_s));
        }
        for l in self.leader.iter().filter(|_| local) {
            v.push(node(l.name.get_ref(), NodeKind::Leader, l.restart, l.max_restarts, l.restart_window_s));
        }
        if let Some(p) = self.policy.as_ref().filter(|p| p.remote.is_none()) {
            v.push(node("policy", NodeKind::Policy, p.restart, p.max_restarts, p.restart_window_s));
        }
        for b in &self.bridge {
            v.push(node(b.name.get_ref(), NodeKind::Bridge, b.restart, b.max_restarts, b.restart_window_s));
        }
        if self.record.is_some() {
            let r = &self.recorder;
            v.push(node("recorder", NodeKind::Recorder, r.restart, r.max_restarts, r.restart_window_s));
        }
        v
    }

    pub fn arm(&self, name: &str) -> Option<&ArmSpec> {
        self.arm.iter().find(|a| a.name.get_ref() == name)
    }

    pub fn leader(&self, name: &str) -> Option<&LeaderSpec> {
        self.leader.iter().find(|a| a.name.get_ref() == name)
    }

    pub fn camera(&self, name: &str) -> Option<&CameraSpec> {
        self.camera.iter().find(|a| a.name.get_ref() == name)
    }

    /// Every follower arm, real, stand-in or simulated, with the node that
    /// publishes its state.
    pub fn followers(&self) -> Vec<Follower> {
        let mut v: Vec<Follower> = self
            .arm
            .iter()
            .map(|a| Follower {
                name: a.name.get_ref().clone(),
                node: a.name.get_ref().clone(),
                lower: a.lower.clone(),
                upper: a.upper.clone(),
                gripper: None,
                robot: match a.driver {
                    ArmDriver::Standin => Some("vx300s"),
                    ArmDriver::Piper => Some("piper"),
                    ArmDriver::Damiao | ArmDriver::Dynamixel | ArmDriver::Feetech => None,
                },
            })
            .collect();
        if let Some(sim) = &self.sim {
            for arm in &sim.arms {
                v.push(Follower {
                    name: arm.get_ref().clone(),
                    node: sim.name.get_ref().clone(),
                    lower: crate::robots::vx300s::LOWER.to_vec(),
                    upper: crate::robots::vx300s::UPPER.to_vec(),
                    gripper: Some(crate::robots::vx300s::GRIPPER),
                    robot: Some("vx300s"),
                });
            }
        }
        v
    }

    /// The dataset's `robot_type`: the recorder's setting, else what the
    /// followers are (LeRobot's names: `aloha` for a ViperX pair or the
    /// ALOHA sim).
    pub fn robot_type(&self) -> String {
        if let Some(t) = &self.recorder.robot_type {
            return t.clone();
        }
        let followers = self.followers();
        let robots: Vec<_> = followers.iter().map(|f| f.robot).collect();
        match robots.as_slice() {
            _ if self.sim.is_some() => "aloha".into(),
            [Some("vx300s"), Some("vx300s")] => "aloha".into(),
            [Some(r), rest @ ..] if rest.iter().all(|x| x == &Some(*r)) => r.to_string(),
            _ => "foresight".into(),
        }
    }

    /// The control mode a run starts in: policy when the setup's policy
    /// starts, teleop when there are pairs to teleoperate, else hold. The
    /// console announces it; a lockstep sim starts in it too, so that none
    /// of its first steps depends on when the announcement arrives.
    pub fn initial_mode(&self) -> crate::msg::Mode {
        use crate::msg::Mode;
        match &self.policy {
            Some(p) if p.start => Mode::Policy,
            _ if self.teleop.is_empty() => Mode::Hold,
            _ => Mode::Teleop,
        }
    }

    /// One name per follower joint, `<arm>_<joint>` (`left_waist`, …,
    /// `left_gripper`) for known robots, `<arm>_q<j>` otherwise.
    pub fn joint_names(&self) -> Vec<String> {
        let mut names = Vec::new();
        for f in self.followers() {
            let known = f.robot.and_then(crate::robots::joint_names).filter(|n| n.len() == f.lower.len());
            for j in 0..f.lower.len() {
                names.push(match known {
                    Some(n) => format!("{}_{}", f.name, n[j]),
                    None => format!("{}_q{j}", f.name),
                });
            }
        }
        names
    }

    /// Every leader arm with the node that publishes it and its joint count.
    pub fn leader_arms(&self) -> Vec<LeaderArm> {
        let mut v = Vec::new();
        for l in &self.leader {
            match l.driver {
                LeaderDriver::Waves | LeaderDriver::Piper | LeaderDriver::Dynamixel | LeaderDriver::Feetech => {
                    v.push(LeaderArm {
                        name: l.name.get_ref().clone(),
                        node: l.name.get_ref().clone(),
                        joints: l.lower.len(),
                    })
                }
                LeaderDriver::Scripted => v.extend(l.arms.iter().map(|a| LeaderArm {
                    name: a.get_ref().clone(),
                    node: l.name.get_ref().clone(),
                    joints: crate::robots::vx300s::LOWER.len(),
                })),
            }
        }
        v
    }

    /// Every camera stream with the node that publishes it.
    /// Depth streams (`<camera>_depth`, u16 mm aligned to the colour
    /// frame): watched like cameras, not recorded nor shown.
    pub fn depth_streams(&self) -> Vec<CameraStream> {
        self.camera
            .iter()
            .filter(|c| c.depth)
            .map(|c| CameraStream {
                name: format!("{}_depth", c.name.get_ref()),
                node: c.name.get_ref().clone(),
                width: c.width,
                height: c.height,
                fps: c.fps,
            })
            .collect()
    }

    pub fn cameras(&self) -> Vec<CameraStream> {
        let mut v: Vec<CameraStream> = self
            .camera
            .iter()
            .map(|c| CameraStream {
                name: c.name.get_ref().clone(),
                node: c.name.get_ref().clone(),
                width: c.width,
                height: c.height,
                fps: c.fps,
            })
            .collect();
        if let Some(cam) = self.sim.as_ref().and_then(|s| s.camera.as_ref().map(|c| (s, c))) {
            v.push(CameraStream {
                name: cam.1.name.get_ref().clone(),
                node: cam.0.name.get_ref().clone(),
                width: cam.1.width,
                height: cam.1.height,
                fps: self.control_hz / f64::from(cam.1.every.max(1)),
            });
        }
        v
    }
}

/// A follower arm as the console sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Follower {
    pub name: String,
    /// The node that publishes its state.
    pub node: String,
    pub lower: Vec<f32>,
    pub upper: Vec<f32>,
    /// The gripper joint, if any: commands to it are clamped like any joint,
    /// but a finger pushed by an object may measure past its range.
    pub gripper: Option<usize>,
    /// Its description under `assets/robots/` (for drawing), if there is one.
    /// Stand-ins have ViperX 300 s joints, so they are drawn as one.
    pub robot: Option<&'static str>,
}

/// A leader arm as the console sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaderArm {
    pub name: String,
    pub node: String,
    pub joints: usize,
}

/// A camera stream as the console sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraStream {
    pub name: String,
    pub node: String,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
}
