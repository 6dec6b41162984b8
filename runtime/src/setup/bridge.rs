//! `[[bridge]]`: services carried to and from another host over Zenoh, and
//! `world = "FILE"`: a host that serves another host's world (its arms,
//! cameras and sim run there; only the policy and the bridge run here).

use std::path::PathBuf;

use serde::Deserialize;
use toml::Spanned;

use super::{Restart, Setup, SetupError};

/// Whether this host listens for its peer or dials it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BridgeMode {
    /// A Zenoh peer: listens and/or connects.
    #[default]
    Peer,
    /// A Zenoh client: connects to a peer or router and fails fast when none answers.
    Client,
}

/// How camera frames cross the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FrameCodec {
    /// JPEG at `jpeg_quality` (480×640 RGB: about 0.3 Mbit per frame at quality 85).
    #[default]
    Jpeg,
    /// The bytes as they are (480×640 RGB at 30 fps: 221 Mbit/s).
    Raw,
}

/// TLS for the link (Zenoh's `tls/` endpoints); mutual when `cert` and `key` are set on both sides.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BridgeTls {
    /// CA that signed the peer's certificate (PEM; relative to the setup file).
    pub root_ca: PathBuf,
    /// This host's certificate and key (PEM).
    #[serde(default)]
    pub cert: Option<PathBuf>,
    #[serde(default)]
    pub key: Option<PathBuf>,
}

/// One `[[bridge]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSpec {
    pub name: Spanned<String>,
    #[serde(default)]
    pub mode: BridgeMode,
    /// Zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Zenoh endpoints of the peer, e.g. `tcp/gpu-host:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Key expressions start here; both hosts of one world use the same.
    /// Absent: `foresight/<world name>`. One policy host serves several
    /// workstations with one host setup (and prefix) per workstation.
    #[serde(default)]
    pub key_prefix: Option<String>,
    /// File holding the shared access key (first line); both hosts need the
    /// same. Also `$FORESIGHT_BRIDGE_KEY`. Absent and unset: no key.
    #[serde(default)]
    pub access_key_file: Option<PathBuf>,
    #[serde(default)]
    pub tls: Option<BridgeTls>,
    /// Topics sent to the peer, by pattern: `camera/*/frame`, `arm/*/state`, `control/mode`.
    #[serde(default)]
    pub export: Vec<Spanned<String>>,
    /// Topics taken from the peer and published here.
    #[serde(default)]
    pub import: Vec<Spanned<String>>,
    #[serde(default)]
    pub frames: FrameCodec,
    #[serde(default = "default_jpeg_quality")]
    pub jpeg_quality: u8,
    /// An arm command or action chunk older than this on arrival is dropped, never executed, ms.
    #[serde(default = "default_max_age_ms")]
    pub max_age_ms: f64,
    /// No answer from the peer for this long: the link is down, ms.
    #[serde(default = "default_link_timeout_ms")]
    pub link_timeout_ms: f64,
    /// In policy mode, with the link up, no arm command from the peer for
    /// this long: the remote policy is taken for hung and the followers hold, ms.
    #[serde(default = "default_quiet_timeout_ms")]
    pub quiet_timeout_ms: f64,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "super::default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "super::default_restart_window_s")]
    pub restart_window_s: f64,
}

fn default_jpeg_quality() -> u8 {
    85
}

fn default_max_age_ms() -> f64 {
    100.0
}

fn default_link_timeout_ms() -> f64 {
    500.0
}

fn default_quiet_timeout_ms() -> f64 {
    2000.0
}

/// Every topic a bridge may carry, as patterns over the setup's names.
pub const BRIDGEABLE: [&str; 10] = [
    "arm/*/state",
    "arm/*/command",
    "camera/*/frame",
    "policy/chunk",
    "policy/imagination",
    "policy/imagination_real",
    "policy/imagination_score",
    "control/mode",
    "sim/status",
    "sim/episode",
];

impl BridgeSpec {
    /// The access key: the file's first line, else `$FORESIGHT_BRIDGE_KEY`.
    pub fn access_key(&self, setup: &Setup) -> Result<Option<String>, SetupError> {
        if let Some(f) = &self.access_key_file {
            let path = setup.relative(f);
            let text = std::fs::read_to_string(&path).map_err(|e| SetupError {
                path: path.clone(),
                line: None,
                message: format!("bridge `{}`: cannot read the access key: {e}", self.name.get_ref()),
            })?;
            let key = text.lines().next().unwrap_or("").trim().to_string();
            if key.is_empty() {
                return Err(SetupError {
                    path,
                    line: None,
                    message: format!("bridge `{}`: the access key file is empty", self.name.get_ref()),
                });
            }
            return Ok(Some(key));
        }
        Ok(std::env::var("FORESIGHT_BRIDGE_KEY").ok().filter(|k| !k.is_empty()))
    }

    /// `foresight/<world>` unless the setup says otherwise.
    pub fn prefix(&self, setup: &Setup) -> String {
        self.key_prefix.clone().unwrap_or_else(|| format!("foresight/{}", setup.world_name()))
    }

    /// The concrete topics `patterns` name in `setup` (`arm/*/state` over
    /// every arm, `camera/*/frame` over every camera stream).
    pub fn topics(setup: &Setup, patterns: &[Spanned<String>]) -> Vec<String> {
        let followers: Vec<String> = setup.followers().into_iter().map(|f| f.name).collect();
        let mut arms = followers.clone();
        arms.extend(setup.leader_arms().into_iter().map(|l| l.name));
        let cameras: Vec<String> = setup.cameras().into_iter().chain(setup.depth_streams()).map(|c| c.name).collect();
        let mut out = Vec::new();
        for p in patterns {
            let p = p.get_ref();
            let names = match (p.split_once("/*/"), p.split('/').next()) {
                // Only followers take commands.
                (Some((_, "command")), Some("arm")) => &followers,
                (Some(_), Some("arm")) => &arms,
                (Some(_), Some("camera")) => &cameras,
                _ => {
                    if !out.contains(p) {
                        out.push(p.clone());
                    }
                    continue;
                }
            };
            let (head, tail) = p.split_once("/*/").expect("matched above");
            for n in names {
                let t = format!("{head}/{n}/{tail}");
                if !out.contains(&t) {
                    out.push(t);
                }
            }
        }
        out
    }
}

/// Whether `topic` is one `pattern` names (`*` stands for one name).
pub fn pattern_matches(pattern: &str, topic: &str) -> bool {
    let (p, t): (Vec<&str>, Vec<&str>) = (pattern.split('/').collect(), topic.split('/').collect());
    p.len() == t.len() && p.iter().zip(&t).all(|(a, b)| *a == "*" || a == b)
}

impl Setup {
    pub(super) fn check_bridges(&self, text: &str) -> Result<(), SetupError> {
        for b in &self.bridge {
            let name = b.name.get_ref();
            if b.listen.is_empty() && b.connect.is_empty() {
                return Err(self.error_at(
                    text,
                    &b.name,
                    format!("bridge `{name}` needs `listen` or `connect` endpoints (e.g. \"tcp/0.0.0.0:7447\")"),
                ));
            }
            for e in b.listen.iter().chain(&b.connect) {
                if !(e.starts_with("tcp/") || e.starts_with("tls/")) {
                    return Err(self.error_at(
                        text,
                        &b.name,
                        format!("bridge `{name}`: endpoint `{e}` must be tcp/HOST:PORT or tls/HOST:PORT"),
                    ));
                }
                if e.starts_with("tls/") && b.tls.is_none() {
                    return Err(self.error_at(
                        text,
                        &b.name,
                        format!("bridge `{name}`: endpoint `{e}` is TLS but the bridge has no [bridge.tls]"),
                    ));
                }
            }
            for p in b.export.iter().chain(&b.import) {
                if !BRIDGEABLE.contains(&p.get_ref().as_str())
                    && !BRIDGEABLE.iter().any(|q| pattern_matches(q, p.get_ref()))
                {
                    return Err(self.error_at(
                        text,
                        p,
                        format!("bridge `{name}` cannot carry `{}`; it carries {}", p.get_ref(), BRIDGEABLE.join(", ")),
                    ));
                }
            }
            let exported = BridgeSpec::topics(self, &b.export);
            for t in BridgeSpec::topics(self, &b.import) {
                if exported.contains(&t) {
                    return Err(self.error_at(
                        text,
                        &b.name,
                        format!("bridge `{name}` both exports and imports `{t}`: it would echo its own messages"),
                    ));
                }
            }
            if !(1..=100).contains(&b.jpeg_quality) {
                return Err(self.error_at(
                    text,
                    &b.name,
                    format!("bridge `{name}`: jpeg_quality = {} must be in 1–100", b.jpeg_quality),
                ));
            }
            if !(b.max_age_ms > 0.0 && b.link_timeout_ms >= 50.0 && b.quiet_timeout_ms >= b.link_timeout_ms) {
                return Err(self.error_at(
                    text,
                    &b.name,
                    format!(
                        "bridge `{name}`: max_age_ms = {} must be > 0, link_timeout_ms = {} at least 50 \
                         and quiet_timeout_ms = {} at least link_timeout_ms",
                        b.max_age_ms, b.link_timeout_ms, b.quiet_timeout_ms
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// What `world = FILE` brought into a host setup.
#[derive(Debug, Clone, PartialEq)]
pub struct ServedWorld {
    /// The world's setup name (the workstation's).
    pub name: String,
    pub path: PathBuf,
}
