//! The setup file: which arms, leaders and cameras a run has, how they are
//! paired, and what the run must achieve. One TOML file under
//! `assets/setups/`; every node process reads the same file.
//!
//! Errors name the file, the line and the field, so a typo is a one-line fix.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use crate::msg::MAX_JOINTS;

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
    /// Which leader drives which follower in teleop.
    #[serde(default)]
    pub teleop: Vec<TeleopPair>,
    #[serde(default)]
    pub checks: Checks,
    #[serde(default)]
    pub rrd: RrdOptions,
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

/// What the launcher does when a node's process dies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Start it again, up to `max_restarts` times.
    #[default]
    OnFailure,
    /// Stop the whole run.
    Never,
}

fn default_max_restarts() -> u32 {
    3
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArmDriver {
    /// Joint-space stand-in: first-order tracking of commands within limits.
    Standin,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    pub name: Spanned<String>,
    pub driver: ArmDriver,
    /// Lower joint limits, rad; one entry per joint.
    pub lower: Vec<f32>,
    /// Upper joint limits, rad.
    pub upper: Vec<f32>,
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
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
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
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderSpec {
    pub name: Spanned<String>,
    pub driver: LeaderDriver,
    pub lower: Vec<f32>,
    pub upper: Vec<f32>,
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
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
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

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopPair {
    pub leader: Spanned<String>,
    pub follower: Spanned<String>,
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
        Self {
            stall_ms: 500,
            max_camera_drops: 0,
            max_tracking_error: 0.2,
            settle_s: 2.0,
        }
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
        Self {
            cameras: None,
            image_hz: 5.0,
        }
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
}

/// The kinds of node process the launcher starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    Arm,
    Leader,
    Camera,
}

impl NodeKind {
    pub const ALL: [NodeKind; 3] = [NodeKind::Arm, NodeKind::Leader, NodeKind::Camera];

    pub fn as_str(self) -> &'static str {
        match self {
            NodeKind::Arm => "arm",
            NodeKind::Leader => "leader",
            NodeKind::Camera => "camera",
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
    pub max_restarts: u32,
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
        setup.check(text)?;
        Ok(setup)
    }

    pub fn name(&self) -> &str {
        self.name.get_ref()
    }

    fn error_at<T>(&self, text: &str, at: &Spanned<T>, message: String) -> SetupError {
        SetupError {
            path: self.path.clone(),
            line: Some(line_col(text, at.span().start)),
            message,
        }
    }

    /// The checks serde cannot do: names, references, limits.
    fn check(&self, text: &str) -> Result<(), SetupError> {
        let valid_name = |s: &str| {
            !s.is_empty()
                && s.len() <= 32
                && s.bytes()
                    .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
        };
        let mut names: Vec<&Spanned<String>> = vec![&self.name];
        names.extend(self.arm.iter().map(|a| &a.name));
        names.extend(self.leader.iter().map(|a| &a.name));
        names.extend(self.camera.iter().map(|c| &c.name));
        for n in &names {
            if !valid_name(n.get_ref()) {
                return Err(self.error_at(
                    text,
                    n,
                    format!(
                        "name `{}` must be 1–32 characters of a-z, 0-9, `_` or `-` (it becomes part of shared-memory names)",
                        n.get_ref()
                    ),
                ));
            }
        }
        for (i, a) in names.iter().enumerate().skip(1) {
            if names[1..i].iter().any(|b| b.get_ref() == a.get_ref()) {
                return Err(self.error_at(
                    text,
                    a,
                    format!("node name `{}` is used twice", a.get_ref()),
                ));
            }
        }
        if !(self.control_hz > 0.0 && self.control_hz <= 2000.0) {
            return Err(SetupError {
                path: self.path.clone(),
                line: None,
                message: format!("control_hz = {} must be in (0, 2000]", self.control_hz),
            });
        }
        if !(0.0..=60.0).contains(&self.hold_after_restart_s) {
            return Err(SetupError {
                path: self.path.clone(),
                line: None,
                message: format!(
                    "hold_after_restart_s = {} must be in 0–60",
                    self.hold_after_restart_s
                ),
            });
        }
        for a in &self.arm {
            self.check_limits(text, &a.name, &a.lower, &a.upper)?;
            if let Some(init) = &a.initial {
                if init.len() != a.lower.len() {
                    return Err(self.error_at(
                        text,
                        &a.name,
                        format!(
                            "arm `{}`: `initial` has {} joints, `lower` has {}",
                            a.name.get_ref(),
                            init.len(),
                            a.lower.len()
                        ),
                    ));
                }
            }
            if !(a.max_step > 0.0) || !(a.time_constant_s > 0.0) || a.watchdog_periods == 0 {
                return Err(self.error_at(
                    text,
                    &a.name,
                    format!(
                        "arm `{}`: max_step, time_constant_s and watchdog_periods must be positive",
                        a.name.get_ref()
                    ),
                ));
            }
        }
        for l in &self.leader {
            self.check_limits(text, &l.name, &l.lower, &l.upper)?;
            if !(0.0..=1.0).contains(&l.amplitude) || !(l.period_s > 0.0) {
                return Err(self.error_at(
                    text,
                    &l.name,
                    format!(
                        "leader `{}`: amplitude must be in 0–1 and period_s positive",
                        l.name.get_ref()
                    ),
                ));
            }
        }
        for c in &self.camera {
            if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 || !(c.fps > 0.0)
            {
                return Err(self.error_at(
                    text,
                    &c.name,
                    format!(
                        "camera `{}`: width and height must be 1–8192 and fps positive",
                        c.name.get_ref()
                    ),
                ));
            }
        }
        for p in &self.teleop {
            let Some(leader) = self
                .leader
                .iter()
                .find(|l| l.name.get_ref() == p.leader.get_ref())
            else {
                return Err(self.error_at(
                    text,
                    &p.leader,
                    format!(
                        "teleop.leader names `{}`, but no [[leader]] has that name ({})",
                        p.leader.get_ref(),
                        self.list(NodeKind::Leader)
                    ),
                ));
            };
            let Some(follower) = self
                .arm
                .iter()
                .find(|a| a.name.get_ref() == p.follower.get_ref())
            else {
                return Err(self.error_at(
                    text,
                    &p.follower,
                    format!(
                        "teleop.follower names `{}`, but no [[arm]] has that name ({})",
                        p.follower.get_ref(),
                        self.list(NodeKind::Arm)
                    ),
                ));
            };
            if leader.lower.len() != follower.lower.len() {
                return Err(self.error_at(
                    text,
                    &p.leader,
                    format!(
                        "teleop pair `{}` → `{}`: the leader has {} joints, the follower {}",
                        p.leader.get_ref(),
                        p.follower.get_ref(),
                        leader.lower.len(),
                        follower.lower.len()
                    ),
                ));
            }
        }
        if let Some(cams) = &self.rrd.cameras {
            for c in cams {
                if !self.camera.iter().any(|k| k.name.get_ref() == c.get_ref()) {
                    return Err(self.error_at(
                        text,
                        c,
                        format!(
                            "rrd.cameras names camera `{}`, which the setup does not define ({})",
                            c.get_ref(),
                            self.list(NodeKind::Camera)
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    fn check_limits(
        &self,
        text: &str,
        name: &Spanned<String>,
        lower: &[f32],
        upper: &[f32],
    ) -> Result<(), SetupError> {
        let n = name.get_ref();
        if lower.is_empty() || lower.len() > MAX_JOINTS || lower.len() != upper.len() {
            return Err(self.error_at(
                text,
                name,
                format!("`{n}`: `lower` and `upper` need the same number of joints, 1–{MAX_JOINTS} (got {} and {})", lower.len(), upper.len()),
            ));
        }
        if let Some(j) = (0..lower.len()).find(|&j| !(lower[j] < upper[j])) {
            return Err(self.error_at(
                text,
                name,
                format!(
                    "`{n}`: joint {j} has lower {} ≥ upper {}",
                    lower[j], upper[j]
                ),
            ));
        }
        Ok(())
    }

    fn list(&self, kind: NodeKind) -> String {
        let names: Vec<String> = self
            .nodes()
            .into_iter()
            .filter(|n| n.kind == kind)
            .map(|n| n.name)
            .collect();
        if names.is_empty() {
            "it defines none".into()
        } else {
            format!("defined: {}", names.join(", "))
        }
    }

    /// Every process the launcher starts, in start order (cameras and arms
    /// before the leaders that drive them).
    pub fn nodes(&self) -> Vec<NodeSpec> {
        let mut v = Vec::new();
        for c in &self.camera {
            v.push(NodeSpec {
                name: c.name.get_ref().clone(),
                kind: NodeKind::Camera,
                restart: c.restart,
                max_restarts: c.max_restarts,
            });
        }
        for a in &self.arm {
            v.push(NodeSpec {
                name: a.name.get_ref().clone(),
                kind: NodeKind::Arm,
                restart: a.restart,
                max_restarts: a.max_restarts,
            });
        }
        for l in &self.leader {
            v.push(NodeSpec {
                name: l.name.get_ref().clone(),
                kind: NodeKind::Leader,
                restart: l.restart,
                max_restarts: l.max_restarts,
            });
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
}
