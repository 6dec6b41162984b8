//! Embedded Python: finds the project's virtual environment and loads the
//! bridge modules shipped inside the binary (the ALOHA sim, python-can,
//! video and HDF5 I/O). Behind the `python` feature.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyModule;

/// The virtual environment whose packages the bridges use:
/// `$FORESIGHT_VENV`, else `$VIRTUAL_ENV`, else the checkout's `.venv`.
fn venv() -> PathBuf {
    std::env::var_os("FORESIGHT_VENV")
        .or_else(|| std::env::var_os("VIRTUAL_ENV"))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.venv")))
}

/// That environment's interpreter, for work done in a child process.
pub fn venv_python() -> PathBuf {
    venv().join("bin").join("python")
}

fn site_packages() -> Vec<PathBuf> {
    let lib = venv().join("lib");
    let Ok(entries) = std::fs::read_dir(&lib) else {
        return Vec::new();
    };
    entries.filter_map(|e| e.ok()).map(|e| e.path().join("site-packages")).filter(|p| p.is_dir()).collect()
}

/// `Kind: message` of a Python exception, on one line.
pub fn describe(py: Python<'_>, e: &PyErr) -> String {
    let text = e.value(py).to_string();
    let kind = e.get_type(py).name().map(|n| n.to_string()).unwrap_or_default();
    format!("{kind}: {text}")
}

/// Imports `name` (a bridge module), from the binary's copy of `code` the
/// first time, after putting the virtual environment on the path.
pub fn bridge<'py>(
    py: Python<'py>,
    name: &std::ffi::CStr,
    file: &std::ffi::CStr,
    code: &std::ffi::CStr,
) -> PyResult<Bound<'py, PyModule>> {
    let module = name.to_str().expect("module names are ASCII");
    // One loader at a time: a module is in sys.modules while its code still
    // runs (and imports release the GIL), so a second thread must not take
    // it half-made. Wait for the lock without the GIL, or the first thread
    // could never finish.
    static LOADING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = loop {
        match LOADING.try_lock() {
            Ok(g) => break g,
            Err(std::sync::TryLockError::Poisoned(e)) => break e.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => {
                py.detach(|| std::thread::sleep(std::time::Duration::from_millis(1)))
            }
        }
    };
    if let Ok(m) = py.import(module) {
        return Ok(m);
    }
    let site = py.import("site")?;
    for dir in site_packages() {
        site.call_method1("addsitedir", (dir.to_string_lossy().into_owned(),))?;
    }
    let m = PyModule::from_code(py, code, file, name)?;
    // Registered so that later calls (and other threads) find the same module.
    py.import("sys")?.getattr("modules")?.set_item(module, &m)?;
    Ok(m)
}
