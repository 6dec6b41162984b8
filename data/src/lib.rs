//! Demonstrations on disk. `v3` writes and reads LeRobotDataset v3.0
//! (parquet + MP4, what LeRobot trains from) crash-safe; `video` turns
//! camera streams into MP4 and back; [`Episode`] is what training reads,
//! whatever the format.

pub mod hdf5;
pub mod v3;
pub mod video;

use std::path::PathBuf;

/// A dataset problem, naming the file and, where it applies, the field.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Video(String),
    #[error("{0}")]
    Invalid(String),
}

impl DataError {
    pub fn file(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        DataError::File { path: path.into(), message: message.to_string() }
    }
}

/// One demonstration as training sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub index: usize,
    pub task: String,
    pub fps: u32,
    /// Seconds since the episode's first frame, measured.
    pub timestamps: Vec<f64>,
    /// `observation.state` per frame.
    pub states: Vec<Vec<f32>>,
    /// `action` per frame.
    pub actions: Vec<Vec<f32>>,
    /// Camera name → RGB frames (height × width × 3), when asked for.
    pub images: Vec<CameraFrames>,
    /// The seed the sim reset the scene to, for a simulated episode.
    pub sim_seed: Option<u32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrames {
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub frames: Vec<Vec<u8>>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.timestamps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.timestamps.is_empty()
    }
}

/// Anything that yields episodes (a v3 dataset, ACT HDF5 files, a
/// simulator), so training does not care where they come from.
pub trait EpisodeSource {
    fn episodes(&self) -> usize;
    fn episode(&self, index: usize, with_images: bool) -> Result<Episode, DataError>;
}
