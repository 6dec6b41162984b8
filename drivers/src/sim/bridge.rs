//! The ALOHA bridge module and the sim's errors, with the fix where known.

use pyo3::prelude::*;
use pyo3::types::PyModule;

use foresight_runtime::python;

/// A failure in the simulation, with what to do about it where known.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SimError(pub String);

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../../python/foresight_aloha.py"));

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
    let text = python::describe(py, &e);
    match hint(&text) {
        "" => SimError(format!("{what}: {text}")),
        h => SimError(format!("{what}: {text}; {h}")),
    }
}

/// The bridge module, loaded once per process.
pub(crate) fn bridge(py: Python<'_>) -> Result<Bound<'_, PyModule>, SimError> {
    python::bridge(py, c"foresight_aloha", c"foresight_aloha.py", BRIDGE)
        .map_err(|e| error(py, "loading the ALOHA simulation", e))
}
