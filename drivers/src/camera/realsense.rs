//! `driver = "realsense"`: an Intel RealSense through `pyrealsense2` — the
//! colour stream as RGB, and depth aligned to it (millimetres, u16) when
//! asked — from a device by serial number, or from a librealsense
//! recording (`.db3`, `.bag`) played back at its own rate as the device.
//! A recording makes the driver testable, and replays a session, on a
//! machine without the camera.

use foresight_runtime::python;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use super::CameraError;

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../../python/foresight_realsense.py"));

/// Which RealSense, and what it streams.
#[derive(Debug, Clone, PartialEq)]
pub struct RealsenseRequest {
    /// The device's serial number (`foresight camera list` shows them).
    pub serial: Option<String>,
    /// A recording played as the device, instead of a serial.
    pub recording: Option<String>,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// Depth aligned to colour, as a second frame of the same size.
    pub depth: bool,
    /// A recording starts over at its end.
    pub looped: bool,
}

impl RealsenseRequest {
    fn what(&self) -> String {
        match (&self.recording, &self.serial) {
            (Some(r), _) => r.clone(),
            (None, Some(s)) => format!("RealSense {s}"),
            (None, None) => "RealSense".into(),
        }
    }
}

/// One frame set read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealsenseFrame {
    /// How long before the read the frame was captured, s, where the device
    /// stamps frames on the host's clock (global or system time).
    pub age_s: Option<f64>,
    /// The device's frame counter.
    pub number: u64,
    /// A depth frame came with it (written into the depth buffer).
    pub has_depth: bool,
}

/// What a read gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RealsenseRead {
    Frame(RealsenseFrame),
    /// Nothing within the timeout.
    Nothing,
    /// A recording that does not loop has ended.
    Ended,
}

/// A connected RealSense, as `camera list` shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct RealsenseDevice {
    pub serial: String,
    pub name: String,
    pub firmware: String,
    pub usb: String,
    /// Colour modes, `WxH@fps`.
    pub modes: Vec<String>,
}

pub struct RealsenseCamera {
    camera: String,
    what: String,
    object: Py<PyAny>,
    width: u32,
    height: u32,
    pub serial: String,
    pub model: String,
}

/// Why a RealSense named in a setup cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RealsenseError {
    #[error("pyrealsense2 could not be loaded: {0}")]
    Unavailable(String),
    #[error(
        "no RealSense with serial {serial} is connected (connected: {}; `foresight camera list` shows them)",
        if connected.is_empty() { "none".to_string() } else { connected.join(", ") }
    )]
    NotConnected { serial: String, connected: Vec<String> },
    #[error("RealSense {serial} ({model}) has no colour mode {mode} (it has: {})", modes.join(" "))]
    NoMode { serial: String, model: String, mode: String, modes: Vec<String> },
}

/// Every connected RealSense.
pub fn list() -> Result<Vec<RealsenseDevice>, RealsenseError> {
    Python::attach(|py| {
        let unavailable = |e: PyErr| RealsenseError::Unavailable(python::describe(py, &e));
        let module =
            python::bridge(py, c"foresight_realsense", c"foresight_realsense.py", BRIDGE).map_err(unavailable)?;
        let found: Vec<(String, String, String, String, Vec<String>)> =
            module.call_method0("list_devices").and_then(|l| l.extract()).map_err(unavailable)?;
        Ok(found
            .into_iter()
            .map(|(serial, name, firmware, usb, modes)| RealsenseDevice { serial, name, firmware, usb, modes })
            .collect())
    })
}

/// The connected device of `serial` if it offers colour at `w`×`h`@`fps`.
pub fn find<'a>(
    devices: &'a [RealsenseDevice],
    serial: &str,
    w: u32,
    h: u32,
    fps: f64,
) -> Result<&'a RealsenseDevice, RealsenseError> {
    let Some(device) = devices.iter().find(|d| d.serial == serial) else {
        let connected = devices.iter().map(|d| d.serial.clone()).collect();
        return Err(RealsenseError::NotConnected { serial: serial.into(), connected });
    };
    let mode = format!("{w}x{h}@{fps}");
    if !device.modes.contains(&mode) {
        let (serial, model, modes) = (serial.into(), device.name.clone(), device.modes.clone());
        return Err(RealsenseError::NoMode { serial, model, mode, modes });
    }
    Ok(device)
}

impl RealsenseCamera {
    pub fn open(camera: &str, req: &RealsenseRequest) -> Result<Self, CameraError> {
        let what = req.what();
        let open_err =
            |message: String| CameraError::Open { camera: camera.to_string(), source_name: what.clone(), message };
        Python::attach(|py| {
            let module = python::bridge(py, c"foresight_realsense", c"foresight_realsense.py", BRIDGE)
                .map_err(|e| open_err(python::describe(py, &e)))?;
            let args = (
                req.serial.as_deref(),
                req.recording.as_deref(),
                req.width,
                req.height,
                req.fps,
                req.depth,
                req.looped,
            );
            let object =
                module.getattr("Camera").and_then(|c| c.call1(args)).map_err(|e| open_err(python::describe(py, &e)))?;
            let (serial, model): (String, String) = object
                .call_method0("describe")
                .and_then(|d| d.extract())
                .map_err(|e| open_err(python::describe(py, &e)))?;
            Ok(Self {
                camera: camera.to_string(),
                what: what.clone(),
                object: object.unbind(),
                width: req.width,
                height: req.height,
                serial,
                model,
            })
        })
    }

    pub fn rgb_len(&self) -> usize {
        (self.width * self.height * 3) as usize
    }

    pub fn depth_len(&self) -> usize {
        (self.width * self.height * 2) as usize
    }

    /// The next frame set: colour into `rgb`, aligned depth into `depth`.
    pub fn read_into(
        &mut self,
        timeout_ms: u32,
        rgb: &mut [u8],
        depth: &mut [u8],
    ) -> Result<RealsenseRead, CameraError> {
        let read_err = |message: String| CameraError::Read {
            camera: self.camera.clone(),
            source_name: self.what.clone(),
            message,
        };
        Python::attach(|py| {
            let r = self
                .object
                .bind(py)
                .call_method1("read", (timeout_ms,))
                .map_err(|e| read_err(python::describe(py, &e)))?;
            if r.is_none() {
                return Ok(RealsenseRead::Nothing);
            }
            if r.extract::<String>().is_ok() {
                return Ok(RealsenseRead::Ended);
            }
            let (colour, z, age_s, number): (Bound<'_, PyBytes>, Option<Bound<'_, PyBytes>>, Option<f64>, u64) =
                r.extract().map_err(|e| read_err(python::describe(py, &e)))?;
            copy_exact(colour.as_bytes(), rgb).ok_or_else(|| read_err(size_error(colour.as_bytes(), rgb)))?;
            if let Some(z) = &z {
                copy_exact(z.as_bytes(), depth).ok_or_else(|| read_err(size_error(z.as_bytes(), depth)))?;
            }
            Ok(RealsenseRead::Frame(RealsenseFrame { age_s, number, has_depth: z.is_some() }))
        })
    }
}

/// Copies a frame that has exactly the expected size; None otherwise.
fn copy_exact(from: &[u8], to: &mut [u8]) -> Option<()> {
    (from.len() == to.len()).then(|| to.copy_from_slice(from))
}

fn size_error(got: &[u8], want: &[u8]) -> String {
    format!("a frame of {} bytes, expected {}", got.len(), want.len())
}

impl Drop for RealsenseCamera {
    fn drop(&mut self) {
        Python::attach(|py| {
            let _ = self.object.bind(py).call_method0("close");
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn d435(serial: &str) -> RealsenseDevice {
        RealsenseDevice {
            serial: serial.into(),
            name: "Intel RealSense D435".into(),
            firmware: "5.16.0.1".into(),
            usb: "3.2".into(),
            modes: vec!["640x480@30".into(), "1280x720@15".into()],
        }
    }

    #[test]
    fn a_serial_and_mode_are_found_or_what_is_there_is_said() {
        let devices = [d435("111"), d435("222")];
        assert_eq!(find(&devices, "222", 640, 480, 30.0).unwrap().serial, "222");
        let missing = find(&devices, "333", 640, 480, 30.0).unwrap_err().to_string();
        assert!(missing.contains("no RealSense with serial 333 is connected (connected: 111, 222;"), "{missing}");
        assert!(find(&[], "333", 640, 480, 30.0).unwrap_err().to_string().contains("(connected: none;"));
        let mode = find(&devices, "111", 1280, 720, 30.0).unwrap_err().to_string();
        assert!(mode.contains("has no colour mode 1280x720@30 (it has: 640x480@30 1280x720@15)"), "{mode}");
    }
}
