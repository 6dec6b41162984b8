//! The JSON report of a run: per stream, per node, what was checked, and
//! the files written. Fields are added freely; the listed ones stay.

use std::collections::BTreeMap;

use foresight_runtime::stats::LatencySummary;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct Report {
    pub ok: bool,
    pub setup: String,
    /// `CLOCK_MONOTONIC` at the start of the run, ns: events' `t_s` count from here.
    pub start_monotonic_ns: u64,
    pub duration_s: f64,
    /// Why `ok` is false (empty when it is true).
    pub failures: Vec<String>,
    pub streams: BTreeMap<String, StreamReport>,
    pub nodes: BTreeMap<String, NodeReport>,
    pub teleop: BTreeMap<String, TrackingReport>,
    /// `foresight eval`: the policy, the seeds and how chunks were executed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eval: Option<EvalReport>,
    /// Simulated task episodes, when the setup has a [sim].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task: Option<crate::episodes::TaskReport>,
    /// The policy's action chunks and their inference latency.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<PolicyReport>,
    /// The policy's imagined futures against what then happened, per horizon
    /// frame (with a tokenizer, once a future has been seen).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub imagination: Option<foresight_core::policy::imagination::ImaginationReport>,
    /// `--record`: where, how many episodes, how the recorder ended.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<RecordingReport>,
    /// With two cameras or more: how far apart in time their frames are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_sync: Option<crate::console::CameraSyncReport>,
    /// Links to other hosts, by bridge name.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub bridges: BTreeMap<String, BridgeReport>,
    /// The window's frame timer, when the run had a window.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window: Option<foresight_ui::WindowSummary>,
    pub events: Vec<Event>,
    pub files: BTreeMap<String, String>,
}

#[derive(Debug, Serialize)]
pub struct StreamReport {
    pub messages: u64,
    pub rate_hz: f64,
    pub drops: u64,
    /// Publish → receive.
    pub latency_us: LatencySummary,
    /// Measurement (capture) → receive.
    pub age_us: LatencySummary,
    pub max_gap_ms: f64,
    /// The node that publishes it.
    pub publisher: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct NodeReport {
    pub kind: String,
    pub restarts: u32,
    /// How the node's last process ended: "stopped", "exit code N", "killed by SIGKILL", …
    pub exit: String,
    /// Every earlier end, oldest first.
    pub history: Vec<String>,
    /// User + system CPU seconds over all its processes (sampled each second).
    pub cpu_s: f64,
    /// The same per second since it first started: 1.0 is one core busy.
    pub cpu_cores: f64,
}

#[derive(Debug, Default, Serialize)]
pub struct TrackingReport {
    pub leader: String,
    pub follower: String,
    /// Follower states compared with the leader (outside settle windows).
    pub samples: u64,
    pub max_error_rad: f64,
    pub mean_error_rad: f64,
    /// Follower states that reported holding (after start-up).
    pub held_states: u64,
    /// Follower states whose command the safety gate clamped (a joint
    /// limit or the maximum step).
    pub clamped_states: u64,
    /// Follower states that reported a device fault.
    pub fault_states: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Event {
    pub t_s: f64,
    pub what: String,
    /// The node it concerns; empty for run-wide events.
    pub node: String,
    pub detail: String,
}

/// The report's `eval` section: what was evaluated and how.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub policy: String,
    pub setup: String,
    pub episodes: u32,
    pub first_seed: u32,
    pub last_seed: u32,
    /// "open loop, whole chunks", "temporal ensembling, k = 0.01", …
    pub execution: String,
    /// Simulated time waits for every command: the score does not depend on the CPU.
    pub lockstep: bool,
    pub imagine_hz: f64,
    /// What the decoder's products ran in here: "f32" or "bf16".
    pub precision: String,
    /// The sim seeds of the checkpoint's demonstrations (its
    /// `training_data.json`); None: it does not say.
    pub training_seeds: Option<SeedSpan>,
    /// How many of the evaluated seeds were among those (only with
    /// `--on-training-seeds`, a diagnostic; otherwise 0).
    pub seeds_in_training: u32,
}

/// A set of seeds in brief: how many, lowest, highest.
#[derive(Debug, Clone, Serialize)]
pub struct SeedSpan {
    pub count: usize,
    pub min: u32,
    pub max: u32,
}

/// The run report's `bridges` section: one link to another host.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BridgeReport {
    /// The peer bridge's name.
    pub peer: String,
    pub up_at_end: bool,
    /// Times the link went down.
    pub downs: u32,
    /// Ping round trips (a few a second).
    pub round_trip_us: LatencySummary,
    pub pings: u64,
    /// The peer's clock minus ours, as last measured.
    pub clock_offset_ms: f64,
    pub samples_out: u64,
    pub samples_in: u64,
    pub bytes_out: u64,
    pub bytes_in: u64,
    /// Commands and chunks older than `max_age_ms` on arrival, never executed.
    pub stale_dropped: u64,
    /// Samples without the access key's signature.
    pub rejected: u64,
}

/// The run report's `policy` section.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PolicyReport {
    pub chunks: usize,
    /// Of those, the ones the followers executed (policy mode).
    pub executed_chunks: usize,
    /// A hash of the executed actions (hex): the same seed gives the same one.
    pub executed_digest: String,
    /// Observation taken → action chunk published (inference and queueing), ms.
    pub inference_ms: LatencySummary,
    pub inference_p90_ms: f64,
    /// Imagined-frame strips received (0 without a tokenizer).
    pub imagined: usize,
}

/// The run report's `recording` section.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingReport {
    pub dir: String,
    /// Episodes saved in this run.
    pub episodes_saved: u32,
    /// Seconds from the last episode's stop to its files being in place.
    pub last_save_s: f32,
    /// Episodes that were recording when the recorder died (each restarted
    /// recorder goes on with the next).
    pub episodes_lost: u32,
    pub state: &'static str,
}
