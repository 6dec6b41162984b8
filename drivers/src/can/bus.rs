//! A python-can `Bus` behind a Rust handle. A reader thread takes the GIL
//! only while python-can works and hands frames over a channel, so a control
//! loop never waits on Python to receive. Sends call python-can directly: a
//! send is one short non-blocking call, and a queue would add a thread hop
//! to every command.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use foresight_runtime::clock::now_ns;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyModule};
use serde::Serialize;

use super::CanFrame;
use foresight_runtime::python;

const BRIDGE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("../../python/foresight_can.py"));

/// Where a bus is: python-can's interface, channel and bitrate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CanSettings {
    /// `socketcan`, `slcan`, `pcan`, `gs_usb`, `kvaser`, `virtual`, …
    pub interface: String,
    pub channel: String,
    pub bitrate: Option<u32>,
}

impl std::fmt::Display for CanSettings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.channel, self.interface)
    }
}

/// A CAN failure, naming the bus.
#[derive(Debug, Clone, thiserror::Error)]
#[error("CAN bus {bus}: {message}")]
pub struct CanError {
    pub bus: String,
    pub message: String,
}

/// What the reader thread hands over.
#[derive(Debug, Clone, PartialEq)]
pub enum CanEvent {
    /// A frame (data, remote or error frame) and when it left python-can.
    Frame { frame: CanFrame, received_ns: u64 },
    /// python-can raised while receiving (bus-off, adapter gone, …).
    BusError(String),
}

/// Per-bus counters, shared by the reader, the senders and the protocols.
#[derive(Debug, Default)]
pub struct BusCounters {
    pub frames_in: AtomicU64,
    pub frames_out: AtomicU64,
    pub error_frames: AtomicU64,
    pub bus_errors: AtomicU64,
    pub send_failures: AtomicU64,
    /// Counted by the protocol that reads the bus.
    pub unknown_ids: AtomicU64,
    pub malformed: AtomicU64,
}

/// A copy of [`BusCounters`] at one moment.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CounterSnapshot {
    pub frames_in: u64,
    pub frames_out: u64,
    pub error_frames: u64,
    pub bus_errors: u64,
    pub send_failures: u64,
    pub unknown_ids: u64,
    pub malformed: u64,
}

impl BusCounters {
    pub fn snapshot(&self) -> CounterSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        CounterSnapshot {
            frames_in: get(&self.frames_in),
            frames_out: get(&self.frames_out),
            error_frames: get(&self.error_frames),
            bus_errors: get(&self.bus_errors),
            send_failures: get(&self.send_failures),
            unknown_ids: get(&self.unknown_ids),
            malformed: get(&self.malformed),
        }
    }

    pub fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

/// One open python-can bus.
pub struct CanBus {
    name: String,
    bus: Arc<Py<PyAny>>,
    module: Arc<Py<PyModule>>,
    rx: Option<Receiver<CanEvent>>,
    counters: Arc<BusCounters>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
}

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

impl CanBus {
    /// Opens the bus and starts its reader thread.
    pub fn open(settings: &CanSettings) -> Result<Self, CanError> {
        let mut bus = Self::open_polled(settings)?;
        let (tx, rx) = mpsc::channel();
        let (handle, module, counters, stop) =
            (bus.bus.clone(), bus.module.clone(), bus.counters.clone(), bus.stop.clone());
        let name = bus.name.clone();
        let reader = std::thread::Builder::new()
            .name(format!("can-{}", settings.channel))
            .spawn(move || read_loop(&name, &handle, &module, &counters, &stop, &tx))
            .map_err(|e| CanError { bus: bus.name.clone(), message: format!("starting the reader thread: {e}") })?;
        bus.rx = Some(rx);
        bus.reader = Some(reader);
        Ok(bus)
    }

    /// Opens the bus without a reader thread: the owner calls
    /// [`CanBus::poll`] itself (simulated devices, which live on a thread of
    /// their own anyway).
    pub fn open_polled(settings: &CanSettings) -> Result<Self, CanError> {
        let name = settings.to_string();
        let fail = |py: Python<'_>, what: &str, e: PyErr| {
            let text = python::describe(py, &e);
            CanError { bus: name.clone(), message: format!("{what}: {text}{}", hint(&text)) }
        };
        let (bus, module) = Python::attach(|py| {
            let module = python::bridge(py, c"foresight_can", c"foresight_can.py", BRIDGE)
                .map_err(|e| fail(py, "loading python-can", e))?;
            let bus = module
                .call_method1("open_bus", (&settings.interface, &settings.channel, settings.bitrate))
                .map_err(|e| fail(py, "opening", e))?;
            Ok::<_, CanError>((bus.unbind(), module.unbind()))
        })?;
        Ok(Self {
            name,
            bus: Arc::new(bus),
            module: Arc::new(module),
            rx: None,
            counters: Arc::new(BusCounters::default()),
            stop: Arc::new(AtomicBool::new(false)),
            reader: None,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn counters(&self) -> &Arc<BusCounters> {
        &self.counters
    }

    pub fn send(&self, frame: &CanFrame) -> Result<(), CanError> {
        let result = Python::attach(|py| {
            let data = PyBytes::new(py, frame.bytes());
            self.module
                .bind(py)
                .call_method1("send", (self.bus.bind(py), frame.id, frame.extended, data))
                .map(|_| ())
                .map_err(|e| python::describe(py, &e))
        });
        match result {
            Ok(()) => {
                BusCounters::bump(&self.counters.frames_out);
                Ok(())
            }
            Err(message) => {
                BusCounters::bump(&self.counters.send_failures);
                Err(CanError { bus: self.name.clone(), message: format!("sending {frame}: {message}") })
            }
        }
    }

    /// Sends frames in order with one call into Python (one GIL hand-over
    /// for a whole command). Stops at the first failure.
    pub fn send_all(&self, frames: &[CanFrame]) -> Result<(), CanError> {
        let result = Python::attach(|py| {
            let items: Vec<(u32, bool, Bound<'_, PyBytes>)> =
                frames.iter().map(|f| (f.id, f.extended, PyBytes::new(py, f.bytes()))).collect();
            self.module
                .bind(py)
                .call_method1("send_many", (self.bus.bind(py), items))
                .map(|_| ())
                .map_err(|e| python::describe(py, &e))
        });
        match result {
            Ok(_) => {
                self.counters.frames_out.fetch_add(frames.len() as u64, Ordering::Relaxed);
                Ok(())
            }
            Err(message) => {
                BusCounters::bump(&self.counters.send_failures);
                Err(CanError { bus: self.name.clone(), message: format!("sending {} frames: {message}", frames.len()) })
            }
        }
    }

    /// Puts an error frame on the bus (simulated faults; tests).
    pub fn send_error_frame(&self) -> Result<(), CanError> {
        Python::attach(|py| {
            self.module.bind(py).call_method1("send_error_frame", (self.bus.bind(py),)).map(|_| ()).map_err(|e| {
                CanError {
                    bus: self.name.clone(),
                    message: format!("sending an error frame: {}", python::describe(py, &e)),
                }
            })
        })
    }

    /// The next event from the reader thread, if one is waiting.
    pub fn try_recv(&self) -> Option<CanEvent> {
        self.rx.as_ref()?.try_recv().ok()
    }

    /// The next event, waiting up to `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<CanEvent> {
        self.rx.as_ref()?.recv_timeout(timeout).ok()
    }

    /// Receives directly (buses opened with [`CanBus::open_polled`]): waits
    /// up to `timeout` for a frame, then takes what else is queued.
    pub fn poll(&self, timeout: Duration, out: &mut Vec<CanEvent>) {
        poll_once(&self.name, &self.bus, &self.module, &self.counters, timeout, out);
    }

    /// Closes the adapter under the handle, as if it were unplugged: every
    /// later send and receive fails. For fault tests and simulated bus-off.
    pub fn pull_plug(&self) {
        Python::attach(|py| {
            let _ = self.module.bind(py).call_method1("shutdown", (self.bus.bind(py),));
        });
    }
}

impl Drop for CanBus {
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
