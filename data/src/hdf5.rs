//! The paper's ACT/ALOHA HDF5 episodes (`episode_N.hdf5`: `/observations/qpos`,
//! `/observations/images/<cam>`, `/action`), read through h5py into the same
//! [`Episode`] as a v3 dataset. The files have no timestamps: frames are at
//! the nominal rate.

use std::path::{Path, PathBuf};

use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyModule};

use crate::{CameraFrames, DataError, Episode, EpisodeSource};
use foresight_runtime::python;

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../python/foresight_hdf5.py"));

fn module(py: Python<'_>) -> Result<Bound<'_, PyModule>, DataError> {
    python::bridge(py, c"foresight_hdf5", c"foresight_hdf5.py", BRIDGE).map_err(|e| {
        DataError::Invalid(format!("loading h5py: {}; run scripts/bootstrap.sh", python::describe(py, &e)))
    })
}

fn h5_err(py: Python<'_>, path: &Path, e: PyErr) -> DataError {
    DataError::file(path, python::describe(py, &e))
}

/// What an episode file holds.
#[derive(Debug, Clone, PartialEq)]
pub struct ActEpisodeInfo {
    pub frames: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Camera, height, width.
    pub cameras: Vec<(String, u32, u32)>,
}

pub fn describe(path: &Path) -> Result<ActEpisodeInfo, DataError> {
    Python::attach(|py| {
        let r = module(py)?
            .call_method1("describe", (path.to_string_lossy().into_owned(),))
            .map_err(|e| h5_err(py, path, e))?;
        let (frames, state_dim, action_dim, cameras): (usize, usize, usize, Vec<(String, u32, u32)>) =
            r.extract().map_err(|e| h5_err(py, path, e))?;
        Ok(ActEpisodeInfo { frames, state_dim, action_dim, cameras })
    })
}

fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// A folder of `episode_N.hdf5` files, in N order.
pub struct ActEpisodes {
    files: Vec<PathBuf>,
    fps: u32,
    task: String,
}

impl ActEpisodes {
    pub fn open(dir: &Path, fps: u32, task: &str) -> Result<Self, DataError> {
        let mut files: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
            .map_err(|e| DataError::file(dir, e))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "hdf5" || x == "h5"))
            .map(|p| {
                let n = p
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.rsplit('_').next())
                    .and_then(|s| s.parse().ok());
                (n.unwrap_or(u64::MAX), p)
            })
            .collect();
        if files.is_empty() {
            return Err(DataError::file(dir, "no .hdf5 episode files"));
        }
        files.sort();
        Ok(Self { files: files.into_iter().map(|(_, p)| p).collect(), fps, task: task.to_string() })
    }

    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl EpisodeSource for ActEpisodes {
    fn episodes(&self) -> usize {
        self.files.len()
    }

    fn episode(&self, index: usize, with_images: bool) -> Result<Episode, DataError> {
        let path = self.files.get(index).ok_or_else(|| DataError::Invalid(format!("no episode {index}")))?;
        let info = describe(path)?;
        Python::attach(|py| {
            let m = module(py)?;
            let p = path.to_string_lossy().into_owned();
            let (q, a): (Bound<'_, PyBytes>, Bound<'_, PyBytes>) =
                m.call_method1("read_vectors", (&p,)).and_then(|r| r.extract()).map_err(|e| h5_err(py, path, e))?;
            let (q, a) = (floats(q.as_bytes()), floats(a.as_bytes()));
            let mut images = Vec::new();
            if with_images {
                for (cam, h, w) in &info.cameras {
                    let size = (*h * *w * 3) as usize;
                    let mut frames = Vec::with_capacity(info.frames);
                    // A block at a time: one file open per block, bounded memory.
                    for start in (0..info.frames).step_by(64) {
                        let r = m.call_method1("read_images", (&p, cam, start, 64)).map_err(|e| h5_err(py, path, e))?;
                        let b = r.cast::<PyBytes>().map_err(|e| h5_err(py, path, PyErr::from(e)))?;
                        frames.extend(b.as_bytes().chunks_exact(size).map(|f| f.to_vec()));
                    }
                    images.push(CameraFrames { camera: cam.clone(), width: *w, height: *h, frames });
                }
            }
            Ok(Episode {
                index,
                task: self.task.clone(),
                fps: self.fps,
                timestamps: (0..info.frames).map(|k| k as f64 / self.fps as f64).collect(),
                states: q.chunks(info.state_dim).map(|c| c.to_vec()).collect(),
                actions: a.chunks(info.action_dim).map(|c| c.to_vec()).collect(),
                images,
                sim_seed: None,
            })
        })
    }
}

/// Writes an ACT-style episode file (test data, and exports).
pub fn write_act_episode(path: &Path, episode: &Episode) -> Result<(), DataError> {
    let dim = episode.states.first().map_or(0, |s| s.len());
    let bytes = |v: &[Vec<f32>]| -> Vec<u8> { v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect() };
    let (h, w) = episode.images.first().map_or((0, 0), |c| (c.height, c.width));
    Python::attach(|py| {
        let images = PyDict::new(py);
        for c in &episode.images {
            let all: Vec<u8> = c.frames.concat();
            images.set_item(&c.camera, PyBytes::new(py, &all)).map_err(|e| h5_err(py, path, e))?;
        }
        module(py)?
            .call_method1(
                "write_episode",
                (
                    path.to_string_lossy().into_owned(),
                    PyBytes::new(py, &bytes(&episode.states)),
                    PyBytes::new(py, &bytes(&episode.actions)),
                    dim,
                    images,
                    h,
                    w,
                ),
            )
            .map_err(|e| h5_err(py, path, e))?;
        Ok(())
    })
}

/// ACT HDF5 episodes → a v3 dataset (appended to if it exists).
pub fn convert_to_v3(
    source: &ActEpisodes,
    out: &Path,
    robot_type: &str,
    video: crate::video::VideoSettings,
) -> Result<usize, DataError> {
    use crate::v3::{CameraSpec, DatasetSpec, DatasetWriter};
    let first = describe(&source.files[0])?;
    let spec = DatasetSpec {
        fps: source.fps,
        robot_type: robot_type.into(),
        state_names: (0..first.state_dim).map(|j| format!("q{j}")).collect(),
        action_names: (0..first.action_dim).map(|j| format!("a{j}")).collect(),
        cameras: first.cameras.iter().map(|(n, h, w)| CameraSpec { name: n.clone(), width: *w, height: *h }).collect(),
    };
    let mut writer = DatasetWriter::open(out, spec, video)?;
    let period_ns = 1_000_000_000 / source.fps as u64;
    for k in 0..source.episodes() {
        let e = source.episode(k, true)?;
        let mut rec = writer.begin(&e.task)?;
        for i in 0..e.len() {
            let images: Vec<&[u8]> = e.images.iter().map(|c| c.frames[i].as_slice()).collect();
            rec.add_frame(1_000_000_000 + i as u64 * period_ns, &e.states[i], &e.actions[i], &images)?;
        }
        writer.commit(rec.finish()?)?;
    }
    Ok(source.episodes())
}
