//! Reading a v3 dataset: `info.json` for what it holds, the episodes
//! metadata for where each episode is, the rows and videos for the data.
//! Works on datasets LeRobot wrote too (many episodes per file).

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::parquet_io::{self, EpisodeMeta};
use super::{info_path, CHUNKS_SIZE};
use crate::{video, CameraFrames, DataError, Episode, EpisodeSource};

/// Where one episode is.
pub type EpisodeInfo = EpisodeMeta;

pub struct Dataset {
    root: PathBuf,
    info: Value,
    fps: u32,
    video_keys: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    tasks: Vec<String>,
}

fn template(root: &Path, t: &str, key: &str, chunk: i64, file: i64) -> PathBuf {
    root.join(
        t.replace("{video_key}", key)
            .replace("{chunk_index:03d}", &format!("{chunk:03}"))
            .replace("{file_index:03d}", &format!("{file:03}")),
    )
}

/// Every file under `dir` (recursively), sorted by path; none if it is missing.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// Every parquet file under `dir`, sorted by path.
pub(crate) fn parquet_files(dir: &Path) -> Vec<PathBuf> {
    files_under(dir).into_iter().filter(|p| p.extension().is_some_and(|x| x == "parquet")).collect()
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let ip = info_path(root);
        let text = std::fs::read_to_string(&ip).map_err(|e| DataError::file(&ip, e))?;
        let info: Value = serde_json::from_str(&text).map_err(|e| DataError::file(&ip, e))?;
        let version = info["codebase_version"].as_str().unwrap_or("");
        if !version.starts_with("v3.") {
            return Err(DataError::file(&ip, format!("codebase_version is `{version}`; this reader reads v3.x")));
        }
        let fps = info["fps"]
            .as_u64()
            .filter(|f| *f > 0)
            .ok_or_else(|| DataError::file(&ip, "`fps` must be a positive integer"))? as u32;
        let features = info["features"].as_object().ok_or_else(|| DataError::file(&ip, "`features` is missing"))?;
        let video_keys: Vec<String> =
            features.iter().filter(|(_, f)| f["dtype"] == "video").map(|(k, _)| k.clone()).collect();
        let total = info["total_episodes"]
            .as_u64()
            .ok_or_else(|| DataError::file(&ip, "`total_episodes` is missing"))? as usize;
        let mut episodes = Vec::new();
        for f in parquet_files(&root.join("meta/episodes")) {
            episodes.extend(parquet_io::read_episode_meta(&f, &video_keys)?);
        }
        // Beyond total_episodes is an episode a crash interrupted: not part of the dataset.
        episodes.retain(|e| (e.episode_index as usize) < total);
        episodes.sort_by_key(|e| e.episode_index);
        if let Some(k) = (0..total).find(|&k| episodes.get(k).is_none_or(|e| e.episode_index as usize != k)) {
            return Err(DataError::file(
                root.join("meta/episodes"),
                format!("info.json says {total} episodes, but episode {k}'s metadata is missing (run `foresight dataset verify --repair`)"),
            ));
        }
        let tasks = parquet_io::read_tasks(&root.join("meta/tasks.parquet"))?;
        Ok(Self { root: root.to_owned(), info, fps, video_keys, episodes, tasks })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn info(&self) -> &Value {
        &self.info
    }

    pub fn fps(&self) -> u32 {
        self.fps
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    pub fn total_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.length as usize).sum()
    }

    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    pub fn video_keys(&self) -> &[String] {
        &self.video_keys
    }

    pub fn episode_info(&self, index: usize) -> Option<&EpisodeMeta> {
        self.episodes.get(index)
    }

    pub fn data_file(&self, e: &EpisodeMeta) -> PathBuf {
        let t = self.info["data_path"].as_str().unwrap_or(super::DATA_PATH);
        template(&self.root, t, "", e.data_chunk, e.data_file)
    }

    pub fn video_file(&self, e: &EpisodeMeta, key: &str) -> Option<PathBuf> {
        let t = self.info["video_path"].as_str()?;
        let v = e.video(key)?;
        Some(template(&self.root, t, key, v.chunk, v.file))
    }

    /// The episode's rows (from its data file, which may hold others).
    pub fn rows(&self, index: usize) -> Result<parquet_io::DataRows, DataError> {
        let e = self.episodes.get(index).ok_or_else(|| DataError::Invalid(format!("no episode {index}")))?;
        let path = self.data_file(e);
        let all = parquet_io::read_data(&path)?;
        let keep: Vec<usize> = (0..all.len()).filter(|&r| all.episode_index[r] == e.episode_index).collect();
        let (sd, ad) = (all.state_dim, all.action_dim);
        let mut rows = parquet_io::DataRows { state_dim: sd, action_dim: ad, ..Default::default() };
        for r in keep {
            rows.state.extend_from_slice(&all.state[r * sd..(r + 1) * sd]);
            rows.action.extend_from_slice(&all.action[r * ad..(r + 1) * ad]);
            rows.timestamp.push(all.timestamp[r]);
            rows.frame_index.push(all.frame_index[r]);
            rows.episode_index.push(all.episode_index[r]);
            rows.index.push(all.index[r]);
            rows.task_index.push(all.task_index[r]);
        }
        Ok(rows)
    }
}

impl EpisodeSource for Dataset {
    fn episodes(&self) -> usize {
        self.len()
    }

    fn episode(&self, index: usize, with_images: bool) -> Result<Episode, DataError> {
        let rows = self.rows(index)?;
        let e = &self.episodes[index];
        let task = rows.task_index.first().and_then(|&t| self.tasks.get(t as usize)).cloned().unwrap_or_default();
        let split = |v: &[f32], d: usize| -> Vec<Vec<f32>> { v.chunks(d.max(1)).map(|c| c.to_vec()).collect() };
        let mut images = Vec::new();
        if with_images {
            for key in &self.video_keys {
                let path = self
                    .video_file(e, key)
                    .ok_or_else(|| DataError::Invalid(format!("episode {index}: no video for {key}")))?;
                let (from, to) = e.video(key).map(|v| (v.from_s, v.to_s)).expect("listed");
                let (frames, _) = video::decode(&path, from, to)?;
                let shape = &self.info["features"][key]["shape"];
                images.push(CameraFrames {
                    camera: key.trim_start_matches("observation.images.").to_string(),
                    height: shape[0].as_u64().unwrap_or(0) as u32,
                    width: shape[1].as_u64().unwrap_or(0) as u32,
                    frames,
                });
            }
        }
        Ok(Episode {
            index,
            task,
            fps: self.fps,
            timestamps: rows.timestamp.iter().map(|&t| t as f64).collect(),
            states: split(&rows.state, rows.state_dim),
            actions: split(&rows.action, rows.action_dim),
            images,
            sim_seed: e.sim_seed.and_then(|s| u32::try_from(s).ok()),
        })
    }
}

/// Files of episodes at or beyond `total` (in this writer's one-episode-per-file
/// layout), and temporary files: what a crash leaves (for verify).
pub(crate) fn files_beyond(root: &Path, total: usize) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for dir in ["data", "meta/episodes", "videos"] {
        for p in files_under(&root.join(dir)) {
            let chunk = p
                .parent()
                .and_then(|c| c.file_name())
                .and_then(|c| c.to_str())
                .and_then(|c| c.strip_prefix("chunk-"))
                .and_then(|c| c.parse::<usize>().ok());
            let file = p
                .file_stem()
                .and_then(|f| f.to_str())
                .and_then(|f| f.strip_prefix("file-"))
                .and_then(|f| f.parse::<usize>().ok());
            match (chunk, file) {
                (Some(c), Some(f)) if c * CHUNKS_SIZE + f >= total => out.push(p),
                (Some(_), Some(_)) => {}
                _ if p.extension().is_some_and(|x| x == "tmp") => out.push(p),
                _ => {}
            }
        }
    }
    out.sort();
    out
}
