//! Writing a v3 dataset one episode at a time, crash-safe.
//!
//! An episode is recorded into `.staging/episode-N/` (its videos encode
//! there on one thread per camera while it records). Committing it moves
//! its files into place (videos, then rows, then its metadata row) and
//! then replaces `meta/stats.json` and `meta/info.json` (temp file and
//! rename). `info.json`'s `total_episodes` is the commit: whatever a crash
//! leaves beyond it is the episode in progress, which [`super::verify`]
//! (and the next writer to open the dataset) removes.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, SyncSender};
use std::thread::JoinHandle;
use std::time::Instant;

use serde_json::Value;

use super::parquet_io::{self, DataRows, EpisodeMeta, EpisodeVideo};
use super::stats::{DatasetStats, FeatureStats};
use super::{chunk_file, data_path, episodes_path, info_json, info_path, video_path, DatasetSpec, Totals};
use crate::video::{VideoEncoder, VideoSettings};
use crate::DataError;

/// Keep every this many frames of a camera for its statistics.
const SAMPLE_EVERY: usize = 25;
/// And every this many pixels of those.
const PIXEL_STRIDE: usize = 37;

pub struct DatasetWriter {
    root: PathBuf,
    spec: DatasetSpec,
    video: VideoSettings,
    tasks: Vec<String>,
    stats: DatasetStats,
    totals: Totals,
    next_index: usize,
    /// A frame whose period differs from 1/fps by more than this fraction
    /// of it is counted as off-period.
    pub period_tolerance: f64,
}

/// What a committed episode looked like.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeSummary {
    pub index: usize,
    pub task: String,
    pub frames: usize,
    pub duration_s: f64,
    pub off_period_frames: usize,
    pub max_period_error_s: f64,
    /// Rows where some camera's frame was older than a period and a half:
    /// that camera had stopped delivering (unplugged, stalled).
    pub stale_camera_frames: usize,
    /// From `finish` (the operator's "stop") to the commit.
    pub save_s: f64,
}

impl DatasetWriter {
    /// Creates the dataset at `root`, or opens it to append more episodes
    /// (after removing what a crash left). Its features must be `spec`'s.
    pub fn open(root: &Path, spec: DatasetSpec, video: VideoSettings) -> Result<Self, DataError> {
        let mut w = DatasetWriter {
            root: root.to_owned(),
            spec,
            video,
            tasks: Vec::new(),
            stats: DatasetStats::default(),
            totals: Totals::default(),
            next_index: 0,
            period_tolerance: 0.2,
        };
        if info_path(root).exists() {
            let report = super::verify(root, true)?;
            for r in &report.repaired {
                tracing::warn!("{}: {r}", root.display());
            }
            let ds = super::Dataset::open(root)?;
            let stored: Option<DatasetSpec> = ds
                .info()
                .get("foresight")
                .and_then(|f| f.get("spec"))
                .and_then(|s| serde_json::from_value(s.clone()).ok());
            if stored.is_none() {
                return Err(DataError::file(
                    info_path(root),
                    "not a dataset Foresight wrote (no `foresight.spec`); it appends only to its own",
                ));
            }
            if stored.as_ref() != Some(&w.spec) {
                return Err(DataError::file(
                    info_path(root),
                    format!("the dataset records other features than this setup: {stored:?} vs {:?}", w.spec),
                ));
            }
            w.tasks = ds.tasks().to_vec();
            w.stats = DatasetStats::load(&root.join("meta/stats.json"))?.unwrap_or_default();
            w.totals = Totals { episodes: ds.len(), frames: ds.total_frames(), tasks: w.tasks.len() };
        } else {
            w.write_meta()?;
        }
        w.next_index = w.totals.episodes;
        Ok(w)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn totals(&self) -> Totals {
        self.totals
    }

    /// Starts recording the next episode.
    pub fn begin(&mut self, task: &str) -> Result<EpisodeRecorder, DataError> {
        let index = self.next_index;
        let staging = self.root.join(".staging").join(format!("episode-{index:06}"));
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| DataError::file(&staging, e))?;
        }
        std::fs::create_dir_all(&staging).map_err(|e| DataError::file(&staging, e))?;
        let mut encoders = Vec::new();
        for cam in &self.spec.cameras {
            let path = staging.join(format!("{}.mp4", cam.key()));
            encoders.push(EncoderThread::spawn(&path, cam.width, cam.height, self.spec.fps, &self.video)?);
        }
        self.next_index += 1;
        Ok(EpisodeRecorder {
            index,
            task: task.to_string(),
            staging,
            fps: self.spec.fps,
            tolerance: self.period_tolerance,
            state_dim: self.spec.state_names.len(),
            action_dim: self.spec.action_names.len(),
            frame_sizes: self.spec.cameras.iter().map(|c| (c.width * c.height * 3) as usize).collect(),
            encoders,
            first_ns: None,
            last_ns: 0,
            rows: DataRows {
                state_dim: self.spec.state_names.len(),
                action_dim: self.spec.action_names.len(),
                ..Default::default()
            },
            samples: vec![Vec::new(); self.spec.cameras.len()],
            off_period: 0,
            max_period_error_s: 0.0,
            stale_camera_frames: 0,
            sim_seed: None,
        })
    }

    /// Throws an episode away (re-record, discard): nothing of it stays.
    pub fn discard(&mut self, ep: EpisodeRecorder) -> Result<(), DataError> {
        let staging = ep.staging.clone();
        drop(ep.encoders);
        let _ = std::fs::remove_dir_all(&staging);
        // Its index is free again if nothing was started after it.
        if self.next_index == ep.index + 1 {
            self.next_index = ep.index;
        }
        Ok(())
    }

    /// Moves a finished episode into the dataset. On failure (a full disk)
    /// the episode is dropped and the dataset is as it was before.
    pub fn commit(&mut self, ep: FinishedEpisode) -> Result<EpisodeSummary, DataError> {
        let (index, staging) = (ep.index, ep.staging.clone());
        let (before_stats, before_totals, before_tasks) = (self.stats.clone(), self.totals, self.tasks.clone());
        let result = self.try_commit(ep);
        if result.is_err() {
            self.stats = before_stats;
            self.totals = before_totals;
            self.tasks = before_tasks;
            self.drop_files_of(index, &staging);
        }
        result
    }

    /// Removes whatever an uncommitted episode left (after a failure).
    fn drop_files_of(&mut self, index: usize, staging: &Path) {
        let _ = std::fs::remove_dir_all(staging);
        let _ = std::fs::remove_file(data_path(&self.root, index));
        let _ = std::fs::remove_file(episodes_path(&self.root, index));
        for cam in &self.spec.cameras {
            let _ = std::fs::remove_file(video_path(&self.root, &cam.key(), index));
        }
        if self.next_index == index + 1 {
            self.next_index = index;
        }
    }

    /// Drops an episode whose recording failed (an encoder could not write).
    pub fn abandon(&mut self, ep: EpisodeRecorder) {
        let (index, staging) = (ep.index, ep.staging.clone());
        drop(ep);
        self.drop_files_of(index, &staging);
    }

    fn try_commit(&mut self, mut ep: FinishedEpisode) -> Result<EpisodeSummary, DataError> {
        if ep.index != self.totals.episodes {
            return Err(DataError::Invalid(format!(
                "episode {} committed out of order (the dataset has {})",
                ep.index, self.totals.episodes
            )));
        }
        let task_index = match self.tasks.iter().position(|t| *t == ep.task) {
            Some(i) => i,
            None => {
                self.tasks.push(ep.task.clone());
                self.tasks.len() - 1
            }
        };
        let n = ep.rows.len();
        let from = self.totals.frames;
        let mut rows = ep.rows;
        rows.episode_index = vec![ep.index as i64; n];
        rows.index = (from as i64..(from + n) as i64).collect();
        rows.task_index = vec![task_index as i64; n];

        let (chunk, file) = chunk_file(ep.index);
        let staged_data = ep.staging.join("data.parquet");
        parquet_io::write_data(&staged_data, &rows)?;
        let duration = rows.timestamp.last().copied().unwrap_or(0.0) as f64 + 1.0 / self.spec.fps as f64;
        let meta = EpisodeMeta {
            episode_index: ep.index as i64,
            tasks: vec![ep.task.clone()],
            length: n as i64,
            data_chunk: chunk as i64,
            data_file: file as i64,
            from_index: from as i64,
            to_index: (from + n) as i64,
            videos: (self.spec.cameras.iter())
                .map(|c| EpisodeVideo {
                    key: c.key(),
                    chunk: chunk as i64,
                    file: file as i64,
                    from_s: 0.0,
                    to_s: duration,
                })
                .collect(),
            meta_chunk: chunk as i64,
            meta_file: file as i64,
            off_period_frames: ep.off_period as i64,
            max_period_error_s: ep.max_period_error_s,
            stale_camera_frames: ep.stale_camera_frames as i64,
            sim_seed: ep.sim_seed.map(i64::from),
        };
        let staged_meta = ep.staging.join("episode.parquet");
        parquet_io::write_episode_meta(&staged_meta, &meta)?;

        // Into place: videos, rows, then the metadata row that lists them.
        for cam in &self.spec.cameras {
            move_into(&ep.staging.join(format!("{}.mp4", cam.key())), &video_path(&self.root, &cam.key(), ep.index))?;
        }
        move_into(&staged_data, &data_path(&self.root, ep.index))?;
        move_into(&staged_meta, &episodes_path(&self.root, ep.index))?;

        for (k, cam) in self.spec.cameras.iter().enumerate() {
            if let Some(s) = ep.samples.get(k).filter(|s| !s.is_empty()) {
                ep.stats.0.insert(cam.key(), FeatureStats::of_images(s, PIXEL_STRIDE));
            }
        }
        for (name, v) in
            [("episode_index", &rows.episode_index), ("index", &rows.index), ("task_index", &rows.task_index)]
        {
            let f: Vec<f32> = v.iter().map(|&x| x as f32).collect();
            ep.stats.0.insert(name.into(), FeatureStats::of_vectors(&f, 1));
        }
        self.stats.merge(&ep.stats);
        self.totals = Totals { episodes: ep.index + 1, frames: from + n, tasks: self.tasks.len() };
        self.write_meta()?;
        remove_staged(&ep.staging);
        Ok(EpisodeSummary {
            index: ep.index,
            task: ep.task,
            frames: n,
            duration_s: duration,
            off_period_frames: ep.off_period,
            max_period_error_s: ep.max_period_error_s,
            stale_camera_frames: ep.stale_camera_frames,
            save_s: ep.finished_at.elapsed().as_secs_f64(),
        })
    }

    /// Tasks, stats and info (the commit point), each replaced whole. All
    /// three are written before any is renamed: a full disk fails the
    /// writes, and then nothing has changed.
    fn write_meta(&self) -> Result<(), DataError> {
        let meta = self.root.join("meta");
        std::fs::create_dir_all(&meta).map_err(|e| DataError::file(&meta, e))?;
        let (tasks, tasks_tmp) = (meta.join("tasks.parquet"), meta.join("tasks.parquet.tmp"));
        let (stats, stats_tmp) = (meta.join("stats.json"), meta.join("stats.json.tmp"));
        let (info, info_tmp) = (info_path(&self.root), meta.join("info.json.tmp"));
        let result = (|| {
            parquet_io::write_tasks(&tasks_tmp, &self.tasks)?;
            write_synced(&stats_tmp, &serde_json::to_vec_pretty(&self.stats.to_json()).expect("stats serialise"))?;
            let info_json: Value = info_json(&self.spec, &self.video, self.totals);
            write_synced(&info_tmp, &serde_json::to_vec_pretty(&info_json).expect("info serialises"))
        })();
        if let Err(e) = result {
            for t in [&tasks_tmp, &stats_tmp, &info_tmp] {
                let _ = std::fs::remove_file(t);
            }
            return Err(e);
        }
        for (tmp, path) in [(&tasks_tmp, &tasks), (&stats_tmp, &stats), (&info_tmp, &info)] {
            std::fs::rename(tmp, path).map_err(|e| DataError::file(path, e))?;
        }
        Ok(())
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(|e| DataError::file(path, e))?;
    f.write_all(bytes).map_err(|e| DataError::file(path, e))?;
    f.sync_all().map_err(|e| DataError::file(path, e))
}

/// Removes an episode's staging directory, and `.staging` itself when that
/// was the last one (it stays while another episode is recording).
fn remove_staged(staging: &Path) {
    let _ = std::fs::remove_dir_all(staging);
    if let Some(parent) = staging.parent() {
        let _ = std::fs::remove_dir(parent);
    }
}

fn move_into(from: &Path, to: &Path) -> Result<(), DataError> {
    if let Some(dir) = to.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::file(dir, e))?;
    }
    std::fs::rename(from, to).map_err(|e| DataError::file(to, format!("moving {} here: {e}", from.display())))
}

/// One camera's encoder on its own thread, fed by a bounded queue.
struct EncoderThread {
    tx: Option<SyncSender<(Vec<u8>, f64)>>,
    handle: Option<JoinHandle<Result<u64, DataError>>>,
}

impl EncoderThread {
    fn spawn(path: &Path, width: u32, height: u32, fps: u32, video: &VideoSettings) -> Result<Self, DataError> {
        let mut encoder = VideoEncoder::create(path, width, height, fps, video)?;
        let (tx, rx) = mpsc::sync_channel::<(Vec<u8>, f64)>(2 * fps as usize);
        let handle = std::thread::Builder::new()
            .name("video-encoder".into())
            .spawn(move || {
                for (rgb, t) in rx {
                    encoder.add(&rgb, t)?;
                }
                encoder.finish()
            })
            .map_err(|e| DataError::Video(format!("starting an encoder thread: {e}")))?;
        Ok(Self { tx: Some(tx), handle: Some(handle) })
    }

    fn send(&self, rgb: Vec<u8>, t: f64) -> Result<(), DataError> {
        let tx = self.tx.as_ref().expect("open until finish");
        tx.send((rgb, t)).map_err(|_| DataError::Video("the video encoder stopped (see its error at finish)".into()))
    }

    fn finish(mut self) -> Result<u64, DataError> {
        drop(self.tx.take());
        self.handle
            .take()
            .expect("joined once")
            .join()
            .map_err(|_| DataError::Video("an encoder thread panicked".into()))?
    }
}

impl Drop for EncoderThread {
    fn drop(&mut self) {
        drop(self.tx.take());
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// An episode being recorded.
pub struct EpisodeRecorder {
    pub index: usize,
    pub task: String,
    staging: PathBuf,
    fps: u32,
    tolerance: f64,
    state_dim: usize,
    action_dim: usize,
    frame_sizes: Vec<usize>,
    encoders: Vec<EncoderThread>,
    first_ns: Option<u64>,
    last_ns: u64,
    rows: DataRows,
    samples: Vec<Vec<Vec<u8>>>,
    off_period: usize,
    max_period_error_s: f64,
    stale_camera_frames: usize,
    sim_seed: Option<u32>,
}

impl EpisodeRecorder {
    /// The row just added carried a camera frame older than a period and a
    /// half (the recorder judges it: it knows the capture times).
    pub fn note_stale_camera_frame(&mut self) {
        self.stale_camera_frames += 1;
    }

    /// Rows so far that carried a stale camera frame.
    pub fn stale_camera_frames(&self) -> usize {
        self.stale_camera_frames
    }

    /// Names the seed a simulated episode's scene was reset to.
    pub fn set_sim_seed(&mut self, seed: u32) {
        self.sim_seed = Some(seed);
    }

    /// One row: the state and action measured at `t_ns` (monotonic clock)
    /// and every camera's frame for it, in the dataset's camera order.
    pub fn add_frame(&mut self, t_ns: u64, state: &[f32], action: &[f32], images: &[&[u8]]) -> Result<(), DataError> {
        if state.len() != self.state_dim || action.len() != self.action_dim || images.len() != self.encoders.len() {
            return Err(DataError::Invalid(format!(
                "episode {}: a frame of {} state, {} action values and {} images; the dataset has {}, {} and {}",
                self.index,
                state.len(),
                action.len(),
                images.len(),
                self.state_dim,
                self.action_dim,
                self.encoders.len()
            )));
        }
        if let Some(k) = (0..images.len()).find(|&k| images[k].len() != self.frame_sizes[k]) {
            return Err(DataError::Invalid(format!(
                "episode {}: camera {k} sent {} bytes, expected {}",
                self.index,
                images[k].len(),
                self.frame_sizes[k]
            )));
        }
        let first = *self.first_ns.get_or_insert(t_ns);
        if t_ns < self.last_ns {
            return Err(DataError::Invalid(format!("episode {}: time went backwards", self.index)));
        }
        if !self.rows.is_empty() {
            let period = (t_ns - self.last_ns) as f64 / 1e9;
            let error = (period - 1.0 / self.fps as f64).abs();
            self.max_period_error_s = self.max_period_error_s.max(error);
            if error > self.tolerance / self.fps as f64 {
                self.off_period += 1;
            }
        }
        self.last_ns = t_ns;
        let t = (t_ns - first) as f64 / 1e9;
        let frame = self.rows.len();
        for (k, img) in images.iter().enumerate() {
            if frame.is_multiple_of(SAMPLE_EVERY) {
                self.samples[k].push(img.to_vec());
            }
            self.encoders[k].send(img.to_vec(), t)?;
        }
        self.rows.state.extend_from_slice(state);
        self.rows.action.extend_from_slice(action);
        self.rows.timestamp.push(t as f32);
        self.rows.frame_index.push(frame as i64);
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Seconds since the first frame.
    pub fn duration_s(&self) -> f64 {
        self.first_ns.map_or(0.0, |f| (self.last_ns - f) as f64 / 1e9)
    }

    /// Stops recording: flushes the videos and computes the statistics.
    /// When a video cannot be flushed (a full disk), the episode's staged
    /// files go, so nothing of it is left for the dataset check to find.
    pub fn finish(mut self) -> Result<FinishedEpisode, DataError> {
        let finished_at = Instant::now();
        let n = self.rows.len();
        let mut encoders = std::mem::take(&mut self.encoders).into_iter().enumerate();
        while let Some((k, enc)) = encoders.next() {
            let flushed = match enc.finish() {
                Ok(frames) if frames as usize == n => Ok(()),
                Ok(frames) => {
                    Err(DataError::Video(format!("episode {}: camera {k} encoded {frames} of {n} frames", self.index)))
                }
                Err(e) => Err(e),
            };
            if let Err(e) = flushed {
                // The other cameras' encoders stop first: nothing writes into what goes.
                drop(encoders);
                remove_staged(&self.staging);
                return Err(e);
            }
        }
        let mut stats = DatasetStats::default();
        stats.0.insert("observation.state".into(), FeatureStats::of_vectors(&self.rows.state, self.state_dim));
        stats.0.insert("action".into(), FeatureStats::of_vectors(&self.rows.action, self.action_dim));
        stats.0.insert("timestamp".into(), FeatureStats::of_vectors(&self.rows.timestamp, 1));
        let frame_index: Vec<f32> = self.rows.frame_index.iter().map(|&i| i as f32).collect();
        stats.0.insert("frame_index".into(), FeatureStats::of_vectors(&frame_index, 1));
        Ok(FinishedEpisode {
            index: self.index,
            task: self.task,
            staging: self.staging,
            rows: self.rows,
            stats,
            samples: self.samples,
            off_period: self.off_period,
            max_period_error_s: self.max_period_error_s,
            stale_camera_frames: self.stale_camera_frames,
            sim_seed: self.sim_seed,
            finished_at,
        })
    }
}

/// A recorded episode whose videos are complete, waiting to be committed.
pub struct FinishedEpisode {
    pub index: usize,
    pub task: String,
    staging: PathBuf,
    rows: DataRows,
    stats: DatasetStats,
    samples: Vec<Vec<Vec<u8>>>,
    off_period: usize,
    max_period_error_s: f64,
    stale_camera_frames: usize,
    sim_seed: Option<u32>,
    finished_at: Instant,
}
