//! `driver = "video"`: any FFmpeg input through PyAV — a file (looped, at
//! its own rate), a network stream, or a capture device by FFmpeg's own
//! name (`input_format = "v4l2"`, `source = "/dev/video0"`) — scaled by
//! FFmpeg to the setup's size. Replays a recorded episode as a live camera,
//! and gives every machine a camera to test with.

use std::collections::BTreeMap;

use foresight_runtime::python;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../../python/foresight_camera.py"));

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera `{camera}`: cannot open `{source_name}`: {message}")]
    Open { camera: String, source_name: String, message: String },
    #[error("camera `{camera}`: reading `{source_name}`: {message}")]
    Read { camera: String, source_name: String, message: String },
}

/// Where a video camera's frames come from.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInput {
    /// A file, a URL, or a device for `input_format`.
    pub source: String,
    /// FFmpeg's input format (`v4l2`, `lavfi`, …); None: guessed from the source.
    pub input_format: Option<String>,
    /// FFmpeg input options (`video_size`, `framerate`, `input_format`, …).
    pub options: BTreeMap<String, String>,
    /// Start a file over at its end.
    pub looped: bool,
}

/// One frame read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VideoFrame {
    /// Presentation time in the source, s (None when the source gives none).
    pub pts_s: Option<f64>,
    /// A looped file started over with this frame.
    pub restarted: bool,
}

pub struct VideoSource {
    camera: String,
    source: String,
    object: Py<PyAny>,
    width: u32,
    height: u32,
    /// The source's codec, size and rate as it reports them.
    pub codec: String,
    pub native_size: (u32, u32),
    pub rate_hz: f64,
}

impl VideoSource {
    pub fn open(camera: &str, input: &VideoInput, width: u32, height: u32) -> Result<Self, CameraError> {
        let open_err = |message: String| CameraError::Open {
            camera: camera.to_string(),
            source_name: input.source.clone(),
            message,
        };
        Python::attach(|py| {
            let module = python::bridge(py, c"foresight_camera", c"foresight_camera.py", BRIDGE)
                .map_err(|e| open_err(python::describe(py, &e)))?;
            let options = PyDict::new(py);
            for (k, v) in &input.options {
                options.set_item(k, v).map_err(|e| open_err(python::describe(py, &e)))?;
            }
            let object = module
                .getattr("Source")
                .and_then(|c| {
                    c.call1((&input.source, input.input_format.as_deref(), options, width, height, input.looped))
                })
                .map_err(|e| open_err(python::describe(py, &e)))?;
            let (codec, w, h, rate): (String, u32, u32, f64) = object
                .call_method0("describe")
                .and_then(|d| d.extract())
                .map_err(|e| open_err(python::describe(py, &e)))?;
            Ok(Self {
                camera: camera.to_string(),
                source: input.source.clone(),
                object: object.unbind(),
                width,
                height,
                codec,
                native_size: (w, h),
                rate_hz: rate,
            })
        })
    }

    pub fn frame_len(&self) -> usize {
        (self.width * self.height * 3) as usize
    }

    /// The next frame into `rgb` (width × height × 3); None at the end of a
    /// file that does not loop.
    pub fn next_into(&mut self, rgb: &mut [u8]) -> Result<Option<VideoFrame>, CameraError> {
        let read_err = |message: String| CameraError::Read {
            camera: self.camera.clone(),
            source_name: self.source.clone(),
            message,
        };
        Python::attach(|py| {
            let r = self.object.bind(py).call_method0("read").map_err(|e| read_err(python::describe(py, &e)))?;
            if r.is_none() {
                return Ok(None);
            }
            let (bytes, pts_s, restarted): (Bound<'_, PyBytes>, Option<f64>, bool) =
                r.extract().map_err(|e| read_err(python::describe(py, &e)))?;
            let b = bytes.as_bytes();
            if b.len() != rgb.len() {
                return Err(read_err(format!("a frame of {} bytes, expected {}", b.len(), rgb.len())));
            }
            rgb.copy_from_slice(b);
            Ok(Some(VideoFrame { pts_s, restarted }))
        })
    }
}

impl Drop for VideoSource {
    fn drop(&mut self) {
        Python::attach(|py| {
            let _ = self.object.bind(py).call_method0("close");
        });
    }
}
