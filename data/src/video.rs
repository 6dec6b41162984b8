//! Camera streams to MP4 (H.264, yuv420p) and back, through PyAV: the same
//! FFmpeg LeRobot decodes with. Each frame carries its measured time as its
//! presentation time. PyAV encodes with the GIL released, so an encoder can
//! run on its own thread while the recording goes on.

use std::path::Path;

use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyModule};

use crate::DataError;
use foresight_runtime::python;

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../python/foresight_video.py"));

fn module(py: Python<'_>) -> Result<Bound<'_, PyModule>, DataError> {
    python::bridge(py, c"foresight_video", c"foresight_video.py", BRIDGE).map_err(|e| {
        let text = python::describe(py, &e);
        let hint = if text.contains("No module named") {
            "; video needs PyAV in the project's virtual environment: run scripts/bootstrap.sh"
        } else {
            ""
        };
        DataError::Video(format!("loading the video bridge: {text}{hint}"))
    })
}

fn video_err(py: Python<'_>, path: &Path, what: &str, e: PyErr) -> DataError {
    DataError::Video(format!("{}: {what}: {}", path.display(), python::describe(py, &e)))
}

/// Loads PyAV now (it takes a moment the first time), so that starting an
/// episode later does not.
pub fn preload() -> Result<(), DataError> {
    Python::attach(|py| module(py).map(|_| ()))
}

/// How videos are encoded (the values go into info.json).
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSettings {
    pub codec: String,
    pub crf: u32,
    /// Keyframe interval: short, so a reader seeking to any frame decodes few.
    pub gop: u32,
    pub preset: String,
}

impl Default for VideoSettings {
    fn default() -> Self {
        Self { codec: "libx264".into(), crf: 23, gop: 10, preset: "veryfast".into() }
    }
}

impl VideoSettings {
    /// The codec's name as a decoder reports it (info.json `video.codec`).
    pub fn stream_codec(&self) -> &str {
        match self.codec.as_str() {
            "libx264" | "h264" => "h264",
            "libsvtav1" | "libaom-av1" => "av1",
            other => other,
        }
    }
}

/// One camera's video being written.
pub struct VideoEncoder {
    encoder: Py<PyAny>,
    path: std::path::PathBuf,
    width: u32,
    height: u32,
}

impl VideoEncoder {
    pub fn create(path: &Path, width: u32, height: u32, fps: u32, s: &VideoSettings) -> Result<Self, DataError> {
        Python::attach(|py| {
            let m = module(py)?;
            let path_str = path.to_string_lossy().into_owned();
            let enc = m
                .getattr("Encoder")
                .and_then(|c| c.call1((path_str, width, height, fps, &s.codec, s.crf, s.gop, &s.preset)))
                .map_err(|e| video_err(py, path, "creating the encoder", e))?;
            Ok(Self { encoder: enc.unbind(), path: path.to_owned(), width, height })
        })
    }

    /// Adds one RGB frame shown at `t_s` seconds into the video.
    pub fn add(&mut self, rgb: &[u8], t_s: f64) -> Result<(), DataError> {
        let want = (self.width * self.height * 3) as usize;
        if rgb.len() != want {
            return Err(DataError::Video(format!(
                "{}: a frame of {} bytes; {}×{} RGB is {want}",
                self.path.display(),
                rgb.len(),
                self.width,
                self.height
            )));
        }
        Python::attach(|py| {
            let bytes = PyBytes::new(py, rgb);
            self.encoder
                .bind(py)
                .call_method1("add", (bytes, t_s))
                .map(|_| ())
                .map_err(|e| video_err(py, &self.path, "encoding", e))
        })
    }

    /// Flushes and closes the file; returns the frames written.
    pub fn finish(self) -> Result<u64, DataError> {
        Python::attach(|py| {
            let n =
                self.encoder.bind(py).call_method0("finish").map_err(|e| video_err(py, &self.path, "finishing", e))?;
            n.extract::<u64>().map_err(|e| video_err(py, &self.path, "finishing", e))
        })
    }
}

/// What a video file holds.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoProbe {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub codec: String,
    /// Presentation times, s, ascending.
    pub times: Vec<f64>,
}

pub fn probe(path: &Path) -> Result<VideoProbe, DataError> {
    Python::attach(|py| {
        let m = module(py)?;
        let r = m
            .call_method1("probe", (path.to_string_lossy().into_owned(),))
            .map_err(|e| video_err(py, path, "reading", e))?;
        let (frames, width, height, codec, times): (usize, u32, u32, String, Vec<f64>) =
            r.extract().map_err(|e| video_err(py, path, "reading", e))?;
        Ok(VideoProbe { frames, width, height, codec, times })
    })
}

/// Decoded RGB frames shown in `[start_s, end_s)`, with their times.
pub fn decode(path: &Path, start_s: f64, end_s: f64) -> Result<(Vec<Vec<u8>>, Vec<f64>), DataError> {
    Python::attach(|py| {
        let m = module(py)?;
        let r = m
            .call_method1("decode", (path.to_string_lossy().into_owned(), start_s, end_s))
            .map_err(|e| video_err(py, path, "decoding", e))?;
        let (frames, times): (Vec<Bound<'_, PyBytes>>, Vec<f64>) =
            r.extract().map_err(|e| video_err(py, path, "decoding", e))?;
        Ok((frames.iter().map(|b| b.as_bytes().to_vec()).collect(), times))
    })
}
