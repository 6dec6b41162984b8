//! The python-can backend of [`super::CanBus`]: every adapter python-can
//! knows (`socketcan`, `slcan`, `pcan`, `gs_usb`, `kvaser`, …). A reader
//! thread takes the GIL only while python-can works and hands frames over a
//! channel, so a control loop never waits on Python to receive. Sends call
//! python-can directly: one short non-blocking call per command.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use foresight_runtime::clock::now_ns;
use foresight_runtime::python;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyModule};

use super::bus::{BusCounters, CanError, CanEvent, CanSettings};
use super::CanFrame;

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../../python/foresight_can.py"));

fn hint(text: &str) -> &'static str {
    if text.contains("No module named 'can'") {
        "; python-can is missing from the project's virtual environment: run scripts/bootstrap.sh \
         (or set FORESIGHT_VENV)"
    } else if text.contains("Network is down") || text.contains("No such device") {
        "; is the interface up? (ip link set can0 up type can bitrate 1000000)"
    } else {
        ""
    }
}

/// One open python-can bus.
pub(super) struct PythonPort {
    name: String,
    bus: Arc<Py<PyAny>>,
    module: Arc<Py<PyModule>>,
    counters: Arc<BusCounters>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
}

impl PythonPort {
    /// Opens `interface` (python-can's name) without a reader thread.
    pub fn open(settings: &CanSettings, interface: &str, counters: Arc<BusCounters>) -> Result<Self, CanError> {
        let name = settings.to_string();
        let fail = |py: Python<'_>, what: &str, e: PyErr| {
            let text = python::describe(py, &e);
            CanError { bus: name.clone(), message: format!("{what}: {text}{}", hint(&text)) }
        };
        let (bus, module) = Python::attach(|py| {
            let module = python::bridge(py, c"foresight_can", c"foresight_can.py", BRIDGE)
                .map_err(|e| fail(py, "loading python-can", e))?;
            let bus = module
                .call_method1("open_bus", (interface, &settings.channel, settings.bitrate))
                .map_err(|e| fail(py, "opening", e))?;
            Ok::<_, CanError>((bus.unbind(), module.unbind()))
        })?;
        Ok(Self {
            name,
            bus: Arc::new(bus),
            module: Arc::new(module),
            counters,
            stop: Arc::new(AtomicBool::new(false)),
            reader: None,
        })
    }

    /// Starts the reader thread; its events come out of the returned channel.
    pub fn start_reader(&mut self, channel: &str) -> Result<Receiver<CanEvent>, CanError> {
        let (tx, rx) = mpsc::channel();
        let (handle, module, counters, stop) =
            (self.bus.clone(), self.module.clone(), self.counters.clone(), self.stop.clone());
        let name = self.name.clone();
        let reader = std::thread::Builder::new()
            .name(format!("can-{channel}"))
            .spawn(move || read_loop(&name, &handle, &module, &counters, &stop, &tx))
            .map_err(|e| CanError { bus: self.name.clone(), message: format!("starting the reader thread: {e}") })?;
        self.reader = Some(reader);
        Ok(rx)
    }

    pub fn send_all(&self, frames: &[CanFrame]) -> Result<(), String> {
        Python::attach(|py| {
            let items: Vec<(u32, bool, Bound<'_, PyBytes>)> =
                frames.iter().map(|f| (f.id, f.extended, PyBytes::new(py, f.bytes()))).collect();
            self.module
                .bind(py)
                .call_method1("send_many", (self.bus.bind(py), items))
                .map(|_| ())
                .map_err(|e| python::describe(py, &e))
        })
    }

    pub fn send_error_frame(&self) -> Result<(), String> {
        Python::attach(|py| {
            self.module
                .bind(py)
                .call_method1("send_error_frame", (self.bus.bind(py),))
                .map(|_| ())
                .map_err(|e| python::describe(py, &e))
        })
    }

    pub fn poll(&self, timeout: Duration, out: &mut Vec<CanEvent>) {
        poll_once(&self.name, &self.bus, &self.module, &self.counters, timeout, out);
    }

    pub fn pull_plug(&self) {
        Python::attach(|py| {
            let _ = self.module.bind(py).call_method1("shutdown", (self.bus.bind(py),));
        });
    }
}

impl Drop for PythonPort {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(reader) = self.reader.take() {
            let _ = reader.join();
        }
        self.pull_plug();
    }
}

const READ_TIMEOUT: Duration = Duration::from_millis(20);

fn read_loop(
    name: &str,
    bus: &Py<PyAny>,
    module: &Py<PyModule>,
    counters: &BusCounters,
    stop: &AtomicBool,
    tx: &mpsc::Sender<CanEvent>,
) {
    let mut batch = Vec::with_capacity(64);
    while !stop.load(Ordering::SeqCst) {
        poll_once(name, bus, module, counters, READ_TIMEOUT, &mut batch);
        let failed = batch.iter().any(|e| matches!(e, CanEvent::BusError(_)));
        for event in batch.drain(..) {
            if tx.send(event).is_err() {
                return;
            }
        }
        if failed {
            // A dead adapter fails at once; do not spin on it.
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

type RawFrame<'py> = (u32, bool, bool, bool, Bound<'py, PyBytes>, f64);

fn poll_once(
    name: &str,
    bus: &Py<PyAny>,
    module: &Py<PyModule>,
    counters: &BusCounters,
    timeout: Duration,
    out: &mut Vec<CanEvent>,
) {
    Python::attach(|py| {
        let result = module.bind(py).call_method1("recv_many", (bus.bind(py), timeout.as_secs_f64(), 64));
        let frames = match result.and_then(|r| r.extract::<Vec<RawFrame<'_>>>()) {
            Ok(frames) => frames,
            Err(e) => {
                BusCounters::bump(&counters.bus_errors);
                out.push(CanEvent::BusError(format!("{name}: receiving: {}", python::describe(py, &e))));
                return;
            }
        };
        let received_ns = now_ns();
        for (id, extended, error, remote, data, _stamp) in frames {
            let bytes = data.as_bytes();
            let len = bytes.len().min(8);
            let mut frame = CanFrame::new(id & 0x1FFF_FFFF, &bytes[..len]);
            (frame.extended, frame.error, frame.remote) = (extended, error, remote);
            BusCounters::bump(&counters.frames_in);
            if error {
                BusCounters::bump(&counters.error_frames);
            }
            if bytes.len() > 8 {
                // CAN FD on a classic-CAN protocol: keep the head, count it.
                BusCounters::bump(&counters.malformed);
            }
            out.push(CanEvent::Frame { frame, received_ns });
        }
    });
}
