//! Embedded Python: finds the project's virtual environment, makes MuJoCo
//! render through EGL, and loads the bridge module shipped in the binary.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyModule;

/// A failure in the simulation, with what to do about it where known.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SimError(pub String);

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../../python/foresight_aloha.py"));

/// The virtual environment whose packages the simulation uses:
/// `$FORESIGHT_VENV`, else `$VIRTUAL_ENV`, else the checkout's `.venv`.
fn venv() -> PathBuf {
    std::env::var_os("FORESIGHT_VENV")
        .or_else(|| std::env::var_os("VIRTUAL_ENV"))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.venv")))
}

fn site_packages() -> Vec<PathBuf> {
    let lib = venv().join("lib");
    let Ok(entries) = std::fs::read_dir(&lib) else {
        return Vec::new();
    };
    entries.filter_map(|e| e.ok()).map(|e| e.path().join("site-packages")).filter(|p| p.is_dir()).collect()
}

fn hint(err: &str) -> &'static str {
    if err.contains("No module named") {
        "the ALOHA simulation needs mujoco, dm-control and gym-aloha in the project's \
         virtual environment: run scripts/bootstrap.sh (or set FORESIGHT_VENV)"
    } else if err.contains("EGL") || err.contains("egl") || err.contains("OpenGL") {
        "offscreen rendering needs EGL: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri, \
         and MUJOCO_GL=egl (the default here)"
    } else {
        ""
    }
}

/// Turns a Python exception into a one-line error with the fix, if known.
pub(crate) fn error(py: Python<'_>, what: &str, e: PyErr) -> SimError {
    let text = e.value(py).to_string();
    let kind = e.get_type(py).name().map(|n| n.to_string()).unwrap_or_default();
    let h = hint(&text);
    if h.is_empty() {
        SimError(format!("{what}: {kind}: {text}"))
    } else {
        SimError(format!("{what}: {kind}: {text}; {h}"))
    }
}

/// The bridge module, loaded once per process.
pub(crate) fn bridge(py: Python<'_>) -> Result<Bound<'_, PyModule>, SimError> {
    if let Ok(m) = py.import("foresight_aloha") {
        return Ok(m);
    }
    let site = py.import("site").map_err(|e| error(py, "python", e))?;
    for dir in site_packages() {
        site.call_method1("addsitedir", (dir.to_string_lossy().into_owned(),))
            .map_err(|e| error(py, "python: adding the virtual environment", e))?;
    }
    PyModule::from_code(py, BRIDGE, c"foresight_aloha.py", c"foresight_aloha")
        .map_err(|e| error(py, "loading the ALOHA simulation", e))
}
