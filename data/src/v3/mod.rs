//! LeRobotDataset v3.0: the layout, `meta/info.json`, and the writer, reader
//! and checker built on them.
//!
//! ```text
//! meta/info.json                              totals, features, path templates
//! meta/stats.json                             per-feature min/max/mean/std/count/quantiles
//! meta/tasks.parquet                          task_index, task (the pandas index)
//! meta/episodes/chunk-000/file-000.parquet    one row per episode: lengths, where its rows and video are
//! data/chunk-000/file-000.parquet             the rows: state, action, timestamp, indices
//! videos/<camera key>/chunk-000/file-000.mp4  one camera's frames
//! ```
//!
//! This writer puts one episode in each data, video and episodes-metadata
//! file (file index = episode index within a chunk of 1000): a crash can
//! then only ever touch the episode in progress. LeRobot reads any number of
//! episodes per file, so the layout is the format's, only with small files.

mod parquet_io;
mod reader;
mod stats;
mod verify;
mod writer;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

pub use reader::{files_under, Dataset, EpisodeInfo};
pub use verify::{verify, VerifyReport};
pub use writer::{DatasetWriter, EpisodeRecorder, EpisodeSummary};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const CHUNKS_SIZE: usize = 1000;
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// Chunk and file index of an episode's files.
pub fn chunk_file(episode: usize) -> (usize, usize) {
    (episode / CHUNKS_SIZE, episode % CHUNKS_SIZE)
}

pub fn data_path(root: &Path, episode: usize) -> PathBuf {
    let (c, f) = chunk_file(episode);
    root.join(format!("data/chunk-{c:03}/file-{f:03}.parquet"))
}

pub fn video_path(root: &Path, key: &str, episode: usize) -> PathBuf {
    let (c, f) = chunk_file(episode);
    root.join(format!("videos/{key}/chunk-{c:03}/file-{f:03}.mp4"))
}

pub fn episodes_path(root: &Path, episode: usize) -> PathBuf {
    let (c, f) = chunk_file(episode);
    root.join(format!("meta/episodes/chunk-{c:03}/file-{f:03}.parquet"))
}

/// The episodes a dataset holds (its `info.json`'s `total_episodes`); 0 for
/// a directory that is not a dataset yet.
pub fn committed_episodes(root: &Path) -> u64 {
    std::fs::read_to_string(info_path(root))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|v| v["total_episodes"].as_u64())
        .unwrap_or(0)
}

pub fn info_path(root: &Path) -> PathBuf {
    root.join("meta/info.json")
}

/// What a dataset records, fixed when it is created.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    pub fps: u32,
    pub robot_type: String,
    /// Names of `observation.state`'s entries (e.g. `left_waist`, …).
    pub state_names: Vec<String>,
    /// Names of `action`'s entries.
    pub action_names: Vec<String>,
    pub cameras: Vec<CameraSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub name: String,
    pub width: u32,
    pub height: u32,
}

impl CameraSpec {
    /// The feature key, `observation.images.<name>`.
    pub fn key(&self) -> String {
        format!("observation.images.{}", self.name)
    }
}

fn vector_feature(names: &[String]) -> Value {
    json!({"dtype": "float32", "shape": [names.len()], "names": names})
}

fn scalar_feature(dtype: &str) -> Value {
    json!({"dtype": dtype, "shape": [1], "names": null})
}

/// `meta/info.json` for `spec` with the given totals.
pub fn info_json(spec: &DatasetSpec, video: &crate::video::VideoSettings, totals: Totals) -> Value {
    let mut features = serde_json::Map::new();
    features.insert("observation.state".into(), vector_feature(&spec.state_names));
    features.insert("action".into(), vector_feature(&spec.action_names));
    for cam in &spec.cameras {
        features.insert(
            cam.key(),
            json!({
                "dtype": "video",
                "shape": [cam.height, cam.width, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": cam.height,
                    "video.width": cam.width,
                    "video.codec": video.stream_codec(),
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": spec.fps,
                    "video.channels": 3,
                    "has_audio": false,
                }
            }),
        );
    }
    features.insert("timestamp".into(), scalar_feature("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar_feature("int64"));
    }
    json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": spec.robot_type,
        "total_episodes": totals.episodes,
        "total_frames": totals.frames,
        "total_tasks": totals.tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": spec.fps,
        "splits": {"train": format!("0:{}", totals.episodes)},
        "data_path": DATA_PATH,
        "video_path": if spec.cameras.is_empty() { Value::Null } else { json!(VIDEO_PATH) },
        "features": features,
        // Ours; LeRobot ignores keys it does not know.
        "foresight": {"spec": spec},
    })
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Totals {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
}
