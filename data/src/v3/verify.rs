//! `foresight dataset verify`: checks a dataset against its own metadata
//! (schema, counts, index continuity, video frame counts and times) and,
//! with `repair`, removes what a crash left behind.

use std::path::Path;

use serde::Serialize;

use super::info_path;
use super::reader::{files_beyond, Dataset};
use crate::{video, DataError};

/// A video frame's time may differ from its row's timestamp by this much
/// (LeRobot's default `tolerance_s`).
pub const TOLERANCE_S: f64 = 1e-4;

#[derive(Debug, Clone, Default, Serialize)]
pub struct VerifyReport {
    pub ok: bool,
    pub episodes: usize,
    pub frames: usize,
    pub problems: Vec<String>,
    pub repaired: Vec<String>,
}

pub fn verify(root: &Path, repair: bool) -> Result<VerifyReport, DataError> {
    let mut report = VerifyReport::default();
    let ip = info_path(root);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ip).map_err(|e| DataError::file(&ip, e))?)
            .map_err(|e| DataError::file(&ip, e))?;
    let total = info["total_episodes"].as_u64().unwrap_or(0) as usize;
    // Our one-episode-per-file layout lets a crash's leftovers be found by name.
    if info.get("foresight").is_some() {
        let staging = root.join(".staging");
        let in_progress = std::fs::read_dir(&staging).map(|mut d| d.next().is_some()).unwrap_or(false);
        if in_progress {
            if repair {
                std::fs::remove_dir_all(&staging).map_err(|e| DataError::file(&staging, e))?;
                report
                    .repaired
                    .push("removed the episode that was being recorded when the writer stopped (.staging)".into());
            } else {
                report.problems.push("an episode was being recorded when the writer stopped (.staging)".into());
            }
        }
        let beyond = files_beyond(root, total);
        if !beyond.is_empty() {
            if repair {
                for f in &beyond {
                    std::fs::remove_file(f).map_err(|e| DataError::file(f, e))?;
                }
                report.repaired.push(format!("removed {} files of the uncommitted episode {total}", beyond.len()));
            } else {
                report.problems.push(format!(
                    "{} files of an episode that was never committed (beyond total_episodes = {total})",
                    beyond.len()
                ));
            }
        }
    }
    let ds = Dataset::open(root)?;
    report.episodes = ds.len();
    let mut next_index = 0i64;
    for k in 0..ds.len() {
        let e = ds.episode_info(k).expect("in range").clone();
        let rows = match ds.rows(k) {
            Ok(r) => r,
            Err(err) => {
                report.problems.push(format!("episode {k}: {err}"));
                continue;
            }
        };
        let n = rows.len();
        report.frames += n;
        let p = &mut report.problems;
        if n as i64 != e.length {
            p.push(format!("episode {k}: {n} rows, its metadata says {}", e.length));
        }
        if e.from_index != next_index || e.to_index != e.from_index + e.length {
            p.push(format!(
                "episode {k}: index range [{}, {}) does not continue from {next_index}",
                e.from_index, e.to_index
            ));
        }
        if rows.index.iter().enumerate().any(|(i, &x)| x != e.from_index + i as i64) {
            p.push(format!("episode {k}: `index` is not continuous from {}", e.from_index));
        }
        if rows.frame_index.iter().enumerate().any(|(i, &x)| x != i as i64) {
            p.push(format!("episode {k}: `frame_index` is not 0, 1, 2, …"));
        }
        if rows.timestamp.windows(2).any(|w| w[1] < w[0]) {
            p.push(format!("episode {k}: timestamps go backwards"));
        }
        next_index = e.to_index;
        for key in ds.video_keys() {
            let Some(path) = ds.video_file(&e, key) else {
                p.push(format!("episode {k}: no video entry for {key}"));
                continue;
            };
            if !path.exists() {
                p.push(format!("episode {k}: {} is missing", path.display()));
                continue;
            }
            let (from, to) = e.video(key).map(|v| (v.from_s, v.to_s)).expect("listed");
            match video::probe(&path) {
                Ok(v) => {
                    let times: Vec<f64> =
                        v.times.iter().copied().filter(|t| *t >= from - 1e-6 && *t < to - 1e-6).collect();
                    if times.len() != n {
                        p.push(format!("episode {k}: {} has {} frames for {n} rows", path.display(), times.len()));
                    } else if let Some(i) =
                        (0..n).find(|&i| (times[i] - from - rows.timestamp[i] as f64).abs() > TOLERANCE_S)
                    {
                        p.push(format!(
                            "episode {k}: {} frame {i} is at {:.6} s, its row at {:.6} s",
                            path.display(),
                            times[i] - from,
                            rows.timestamp[i]
                        ));
                    }
                }
                Err(err) => p.push(format!("episode {k}: {err}")),
            }
        }
    }
    let p = &mut report.problems;
    if info["total_frames"].as_u64() != Some(report.frames as u64) {
        p.push(format!("info.json total_frames = {}, the episodes hold {}", info["total_frames"], report.frames));
    }
    if let Ok(Some(stats)) = super::stats::DatasetStats::load(&root.join("meta/stats.json")) {
        if let Some(s) = stats.0.get("observation.state").filter(|s| s.count != report.frames as u64) {
            p.push(format!(
                "stats.json counts {} frames of observation.state, the dataset has {}",
                s.count, report.frames
            ));
        }
    }
    report.ok = report.problems.is_empty();
    Ok(report)
}
