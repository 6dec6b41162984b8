//! The ports a process holds: publishers that stamp and announce what they
//! send, subscribers that count what they receive.

use std::rc::Rc;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::sample::Sample;

use super::{service_error, BusError, Ipc};
use crate::clock::now_ns;
use crate::msg::{Header, Message};
use crate::stats::{LatencySamples, SequenceTracker};

fn stamp(header: &mut Header, sequence: &mut u64) {
    header.sequence = *sequence;
    *sequence += 1;
    header.publish_ns = now_ns();
    if header.timestamp_ns == 0 {
        header.timestamp_ns = header.publish_ns;
    }
}

pub struct Publisher<T: Message> {
    pub(super) port: iceoryx2::port::publisher::Publisher<Ipc, T, ()>,
    pub(super) wake: Rc<Notifier<Ipc>>,
    pub(super) sequence: u64,
    pub(super) service: String,
}

impl<T: Message> Publisher<T> {
    /// Sends `msg`, filling in its sequence number and send time (and its
    /// timestamp, when the caller left it 0).
    pub fn publish(&mut self, mut msg: T) -> Result<(), BusError> {
        stamp(msg.header_mut(), &mut self.sequence);
        self.relay(msg)
    }

    /// Sends `msg` with the header it carries: a bridge passes on another
    /// host's sequence numbers and times (already in this host's clock), so
    /// gaps and ages downstream are the whole trip's.
    pub fn relay(&mut self, msg: T) -> Result<(), BusError> {
        self.port.send_copy(msg).map_err(|e| service_error("cannot send on", &self.service, e))?;
        // A missed wake-up only delays a reader until its timeout.
        let _ = self.wake.notify();
        Ok(())
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// Connects subscribers that joined since the last send and hands them
    /// the history (the last message). Sending does this too; call it where a
    /// topic is sent rarely, like the control mode.
    pub fn update_connections(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.port.update_connections().map_err(|e| service_error("cannot connect on", &self.service, e))
    }
}

/// Publisher of `[u8]` slices written in place in shared memory.
pub struct SlicePublisher<H: Message + Default> {
    pub(super) port: iceoryx2::port::publisher::Publisher<Ipc, [u8], H>,
    pub(super) wake: Rc<Notifier<Ipc>>,
    pub(super) sequence: u64,
    pub(super) service: String,
}

impl<H: Message + Default> SlicePublisher<H> {
    /// Connects subscribers that joined since the last send and hands them
    /// the history, as [`Publisher::update_connections`] does.
    pub fn update_connections(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.port.update_connections().map_err(|e| service_error("cannot connect on", &self.service, e))
    }

    /// Loans `len` bytes of shared memory, lets `fill` write them in place
    /// and sends them with `header`.
    pub fn publish_with(&mut self, header: H, len: usize, fill: impl FnOnce(&mut [u8])) -> Result<(), BusError> {
        self.try_publish_with(header, len, |b| {
            fill(b);
            Ok::<(), std::convert::Infallible>(())
        })?
        .map_err(|never| match never {})
    }

    /// As [`publish_with`](Self::publish_with), for a `fill` that can fail
    /// (a corrupt camera frame): on `Err` nothing is sent and the loan goes
    /// back. The outer error is the bus's, the inner one `fill`'s.
    pub fn try_publish_with<E>(
        &mut self,
        header: H,
        len: usize,
        fill: impl FnOnce(&mut [u8]) -> Result<(), E>,
    ) -> Result<Result<(), E>, BusError> {
        self.send(header, len, fill, false)
    }

    /// As [`publish_with`](Self::publish_with), keeping `header` as it is
    /// (see [`Publisher::relay`]).
    pub fn relay_with(&mut self, header: H, len: usize, fill: impl FnOnce(&mut [u8])) -> Result<(), BusError> {
        self.send(
            header,
            len,
            |b| {
                fill(b);
                Ok::<(), std::convert::Infallible>(())
            },
            true,
        )?
        .map_err(|never| match never {})
    }

    fn send<E>(
        &mut self,
        mut header: H,
        len: usize,
        fill: impl FnOnce(&mut [u8]) -> Result<(), E>,
        relayed: bool,
    ) -> Result<Result<(), E>, BusError> {
        let mut sample =
            self.port.loan_slice_uninit(len).map_err(|e| service_error("cannot loan on", &self.service, e))?;
        {
            let payload = sample.payload_mut();
            // SAFETY: the loaned bytes are mapped shared memory, which always
            // holds initialised bytes (zero pages or an earlier sample); `fill`
            // is expected to overwrite all of them.
            let bytes = unsafe { core::slice::from_raw_parts_mut(payload.as_mut_ptr() as *mut u8, payload.len()) };
            if let Err(e) = fill(bytes) {
                return Ok(Err(e));
            }
        }
        if !relayed {
            stamp(header.header_mut(), &mut self.sequence);
        }
        *sample.user_header_mut() = header;
        // SAFETY: see above; every byte is initialised.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| service_error("cannot send on", &self.service, e))?;
        let _ = self.wake.notify();
        Ok(Ok(()))
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// What one subscriber saw of a stream.
#[derive(Debug, Clone)]
pub struct StreamStats {
    pub service: String,
    pub messages: u64,
    /// Per-publisher sequence numbers; gaps are drops.
    pub sequence: SequenceTracker,
    /// Publish → receive, µs.
    pub latency: LatencySamples,
    /// Measurement (capture) → receive, µs.
    pub age: LatencySamples,
    pub first_ns: u64,
    pub last_ns: u64,
    /// Longest silence between two messages, ns.
    pub max_gap_ns: u64,
    /// Silences longer than [`StreamStats::GAP_NOTE_NS`]: (start, end) ns.
    pub long_gaps: Vec<(u64, u64)>,
}

impl StreamStats {
    /// Silences longer than this are kept for the report's stall check.
    pub const GAP_NOTE_NS: u64 = 100_000_000;

    pub(super) fn new(service: &str) -> Self {
        Self {
            service: service.to_string(),
            messages: 0,
            sequence: SequenceTracker::default(),
            latency: LatencySamples::default(),
            age: LatencySamples::default(),
            first_ns: 0,
            last_ns: 0,
            max_gap_ns: 0,
            long_gaps: Vec::new(),
        }
    }

    fn record(&mut self, publisher: u128, h: &Header) {
        let now = now_ns();
        self.sequence.observe(publisher, h.sequence);
        self.messages += 1;
        self.latency.record_us(now.saturating_sub(h.publish_ns) as f64 / 1e3);
        self.age.record_us(now.saturating_sub(h.timestamp_ns) as f64 / 1e3);
        if self.first_ns == 0 {
            self.first_ns = now;
        } else {
            let gap = now - self.last_ns;
            self.max_gap_ns = self.max_gap_ns.max(gap);
            if gap > Self::GAP_NOTE_NS {
                self.long_gaps.push((self.last_ns, now));
            }
        }
        self.last_ns = now;
    }

    pub fn drops(&self) -> u64 {
        self.sequence.drops()
    }

    /// Messages per second between the first and the last one.
    pub fn rate_hz(&self) -> f64 {
        if self.messages < 2 || self.last_ns <= self.first_ns {
            return 0.0;
        }
        (self.messages - 1) as f64 / ((self.last_ns - self.first_ns) as f64 / 1e9)
    }
}

pub struct Subscriber<T: Message> {
    pub(super) port: iceoryx2::port::subscriber::Subscriber<Ipc, T, ()>,
    pub(super) stats: StreamStats,
}

impl<T: Message> Subscriber<T> {
    /// The next queued message, if any.
    pub fn try_recv(&mut self) -> Result<Option<T>, BusError> {
        match self.port.receive() {
            Ok(Some(sample)) => {
                let msg = *sample.payload();
                self.stats.record(sample.origin().value(), msg.header());
                Ok(Some(msg))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(service_error("cannot receive on", &self.stats.service, e)),
        }
    }

    /// Drains the queue and returns the newest message, if any arrived.
    pub fn latest(&mut self) -> Result<Option<T>, BusError> {
        let mut last = None;
        while let Some(m) = self.try_recv()? {
            last = Some(m);
        }
        Ok(last)
    }

    pub fn stats(&self) -> &StreamStats {
        &self.stats
    }
}

/// A received slice, read in place in shared memory.
pub struct SliceSample<H: Message + Default> {
    sample: Sample<Ipc, [u8], H>,
}

impl<H: Message + Default> SliceSample<H> {
    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }
}

pub struct SliceSubscriber<H: Message + Default> {
    pub(super) port: iceoryx2::port::subscriber::Subscriber<Ipc, [u8], H>,
    pub(super) stats: StreamStats,
}

impl<H: Message + Default> SliceSubscriber<H> {
    pub fn try_recv(&mut self) -> Result<Option<SliceSample<H>>, BusError> {
        match self.port.receive() {
            Ok(Some(sample)) => {
                let h = *sample.user_header().header();
                self.stats.record(sample.origin().value(), &h);
                Ok(Some(SliceSample { sample }))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(service_error("cannot receive on", &self.stats.service, e)),
        }
    }

    /// Drains the queue, keeping only the newest slice.
    pub fn latest(&mut self) -> Result<Option<SliceSample<H>>, BusError> {
        let mut last = None;
        while let Some(s) = self.try_recv()? {
            last = Some(s);
        }
        Ok(last)
    }

    pub fn stats(&self) -> &StreamStats {
        &self.stats
    }
}

pub struct WakeListener {
    pub(super) listener: Listener<Ipc>,
}

impl WakeListener {
    /// Returns when any publisher of the run sent, or after `timeout`.
    pub fn wait(&self, timeout: Duration) {
        let _ = self.listener.timed_wait(|_| {}, timeout);
    }
}
