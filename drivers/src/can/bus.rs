//! A CAN bus behind one Rust handle, whichever backend carries it: the
//! native in-process `virtual` interface, or python-can for adapters
//! (`python_bus.rs`). Frames arrive on a channel, so a control loop never
//! waits on Python to receive; counters are kept the same way for both.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::Duration;

use foresight_runtime::clock::now_ns;
use serde::Serialize;

use super::python_bus::PythonPort;
use super::virtual_bus::VirtualPort;
use super::CanFrame;

/// Where a bus is: the interface, channel and bitrate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CanSettings {
    /// `virtual` (native, in this process), or a python-can interface:
    /// `socketcan`, `slcan`, `pcan`, `gs_usb`, `kvaser`, … A `python-can:`
    /// prefix forces python-can (`python-can:virtual` is python-can's own).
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
    /// A frame (data, remote or error frame) and when it arrived (virtual:
    /// when it was sent; python-can: when it left python-can).
    Frame { frame: CanFrame, received_ns: u64 },
    /// Receiving failed (bus-off, adapter gone, …).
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

/// The prefix that sends an interface to python-can even where a native one exists.
pub const PYTHON_CAN_PREFIX: &str = "python-can:";

enum Port {
    Virtual(VirtualPort),
    Python(PythonPort),
}

/// One open bus.
pub struct CanBus {
    name: String,
    port: Port,
    rx: Option<Receiver<CanEvent>>,
    counters: Arc<BusCounters>,
    /// When a closed virtual bus last reported so: once per [`CLOSED_REPORT_NS`].
    closed_reported_ns: AtomicU64,
}

/// How often a closed virtual bus reports its failure, like python-can's
/// reader retrying a dead adapter.
const CLOSED_REPORT_NS: u64 = 50_000_000;

impl CanBus {
    /// Opens the bus; its frames come out of [`CanBus::try_recv`] and
    /// [`CanBus::recv_timeout`].
    pub fn open(settings: &CanSettings) -> Result<Self, CanError> {
        let mut bus = Self::open_polled(settings)?;
        if let Port::Python(port) = &mut bus.port {
            bus.rx = Some(port.start_reader(&settings.channel)?);
        }
        Ok(bus)
    }

    /// Opens the bus without a reader thread: the owner calls
    /// [`CanBus::poll`] itself (simulated devices, which live on a thread of
    /// their own anyway). A virtual bus needs no thread either way.
    pub fn open_polled(settings: &CanSettings) -> Result<Self, CanError> {
        let counters = Arc::new(BusCounters::default());
        let (port, rx) = match settings.interface.strip_prefix(PYTHON_CAN_PREFIX) {
            None if settings.interface == "virtual" => {
                let (port, rx) = VirtualPort::open(&settings.channel);
                (Port::Virtual(port), Some(rx))
            }
            forced => {
                let interface = forced.unwrap_or(&settings.interface);
                (Port::Python(PythonPort::open(settings, interface, counters.clone())?), None)
            }
        };
        Ok(Self { name: settings.to_string(), port, rx, counters, closed_reported_ns: AtomicU64::new(0) })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn counters(&self) -> &Arc<BusCounters> {
        &self.counters
    }

    pub fn send(&self, frame: &CanFrame) -> Result<(), CanError> {
        self.send_all(std::slice::from_ref(frame))
    }

    /// Sends frames in order with one call into the backend (for python-can,
    /// one GIL hand-over for a whole command). Stops at the first failure.
    pub fn send_all(&self, frames: &[CanFrame]) -> Result<(), CanError> {
        let result = match &self.port {
            Port::Virtual(port) => port.send_all(frames),
            Port::Python(port) => port.send_all(frames),
        };
        match result {
            Ok(()) => {
                self.counters.frames_out.fetch_add(frames.len() as u64, Ordering::Relaxed);
                Ok(())
            }
            Err(message) => {
                BusCounters::bump(&self.counters.send_failures);
                let what = match frames {
                    [one] => one.to_string(),
                    _ => format!("{} frames", frames.len()),
                };
                Err(CanError { bus: self.name.clone(), message: format!("sending {what}: {message}") })
            }
        }
    }

    /// Puts an error frame on the bus (simulated faults; tests).
    pub fn send_error_frame(&self) -> Result<(), CanError> {
        let result = match &self.port {
            Port::Virtual(port) => port.send_all(&[CanFrame::error_frame(0)]),
            Port::Python(port) => port.send_error_frame(),
        };
        result.map_err(|e| CanError { bus: self.name.clone(), message: format!("sending an error frame: {e}") })
    }

    /// The next event, if one is waiting.
    pub fn try_recv(&self) -> Option<CanEvent> {
        if self.is_closed_virtual() {
            return self.closed_event();
        }
        let event = self.rx.as_ref()?.try_recv().ok()?;
        Some(self.count_in(event))
    }

    /// The next event, waiting up to `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<CanEvent> {
        if self.is_closed_virtual() {
            let event = self.closed_event();
            if event.is_none() {
                std::thread::sleep(timeout);
            }
            return event;
        }
        let event = self.rx.as_ref()?.recv_timeout(timeout).ok()?;
        Some(self.count_in(event))
    }

    /// Receives directly (buses opened with [`CanBus::open_polled`]): waits
    /// up to `timeout` for a frame, then takes what else is queued.
    pub fn poll(&self, timeout: Duration, out: &mut Vec<CanEvent>) {
        match &self.port {
            Port::Python(port) => port.poll(timeout, out),
            Port::Virtual(_) => {
                out.extend(self.recv_timeout(timeout));
                while out.len() < 64 {
                    let Some(event) = self.try_recv() else { break };
                    out.push(event);
                }
            }
        }
    }

    /// Closes the adapter under the handle, as if it were unplugged: every
    /// later send and receive fails. For fault tests and simulated bus-off.
    pub fn pull_plug(&self) {
        match &self.port {
            Port::Virtual(port) => port.close(),
            Port::Python(port) => port.pull_plug(),
        }
    }

    /// The python-can reader counts as it receives; virtual frames are
    /// counted here, as they are taken.
    fn count_in(&self, event: CanEvent) -> CanEvent {
        if let (Port::Virtual(_), CanEvent::Frame { frame, .. }) = (&self.port, &event) {
            BusCounters::bump(&self.counters.frames_in);
            if frame.error {
                BusCounters::bump(&self.counters.error_frames);
            }
        }
        event
    }

    fn is_closed_virtual(&self) -> bool {
        matches!(&self.port, Port::Virtual(port) if port.is_closed())
    }

    /// A closed virtual bus fails its receives, as python-can's does once
    /// shut down: an error every [`CLOSED_REPORT_NS`], nothing between.
    fn closed_event(&self) -> Option<CanEvent> {
        let now = now_ns();
        let last = self.closed_reported_ns.load(Ordering::Relaxed);
        if last != 0 && now - last < CLOSED_REPORT_NS {
            return None;
        }
        self.closed_reported_ns.store(now, Ordering::Relaxed);
        BusCounters::bump(&self.counters.bus_errors);
        Some(CanEvent::BusError(format!("{}: receiving: the adapter is closed", self.name)))
    }
}
