//! `foresight bench bus`: publish→receive latency of camera-sized frames
//! through iceoryx2 and, side by side in the same run, through a Unix domain
//! socket (the copy-based baseline).
//!
//! Sender and receiver are separate processes, as on the real bus. Both read
//! `CLOCK_MONOTONIC`, which all processes on the machine share, so receive
//! time minus send time is the transport's latency.
//!
//! Each transport is measured with two receivers: one that *spins* (polls
//! without sleeping: the transport's own latency) and one that *waits*
//! (blocks until woken: the wake event for iceoryx2, a blocking read for the
//! socket; this adds the kernel's wake-up time, which is what the nodes pay).

use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, ensure, Context, Result};
use foresight_runtime::bus::{self, Bus};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::stats::LatencySamples;
use foresight_runtime::{FrameHeader, PixelFormat};

/// Messages sent before the measured ones and left out of the numbers, so
/// first-touch costs (page faults, mapping the publisher's memory) do not
/// count as transport latency.
const WARMUP: u64 = 10;
/// UDS message header: sequence, send time (ns), payload length; LE u64s.
const UDS_HEADER: usize = 24;

/// How the receiver learns that a message is there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Receiver {
    /// Poll without sleeping.
    Spin,
    /// Block until woken.
    Wait,
}

impl Receiver {
    fn as_str(self) -> &'static str {
        match self {
            Receiver::Spin => "spin",
            Receiver::Wait => "wait",
        }
    }
}

#[derive(Debug, Clone)]
pub struct BusBenchOptions {
    pub seconds: f64,
    pub rate_hz: f64,
    /// Frame sizes (width, height) of RGB8 frames.
    pub sizes: Vec<(u32, u32)>,
    pub receivers: Vec<Receiver>,
    pub json: bool,
}

impl Default for BusBenchOptions {
    fn default() -> Self {
        let sizes = vec![(640, 480), (1280, 720), (1920, 1080)];
        Self { seconds: 10.0, rate_hz: 50.0, sizes, receivers: vec![Receiver::Spin, Receiver::Wait], json: false }
    }
}

#[derive(Debug, serde::Serialize)]
struct BusResult {
    transport: &'static str,
    receiver: &'static str,
    width: u32,
    height: u32,
    bytes: usize,
    /// Measured messages received; warm-up ones are not counted.
    messages: u64,
    /// Measured messages sent but never received.
    drops: u64,
    warmup_messages: u64,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

/// One transport at one frame size.
struct Case<'a> {
    transport: &'static str,
    receiver: Receiver,
    width: u32,
    height: u32,
    opts: &'a BusBenchOptions,
    exe: &'a Path,
    setup: &'a str,
    socket: PathBuf,
}

impl Case<'_> {
    fn bytes(&self) -> usize {
        frame_bytes(self.width, self.height)
    }

    fn total(&self) -> u64 {
        total_messages(self.opts.seconds, self.opts.rate_hz)
    }

    fn spawn(&self) -> Result<Sender> {
        let (w, h) = (self.width.to_string(), self.height.to_string());
        let (rate, seconds) = (self.opts.rate_hz.to_string(), self.opts.seconds.to_string());
        let child = Command::new(self.exe)
            .args(["bench", "bus-sender", "--transport", self.transport])
            .args(["--width", &w, "--height", &h, "--rate", &rate, "--seconds", &seconds])
            .args(["--setup-name", self.setup, "--socket"])
            .arg(&self.socket)
            .stdin(Stdio::null())
            // Our stdout carries the results; the sender has nothing to add.
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start the sender {}", self.exe.display()))?;
        Ok(Sender(child))
    }
}

/// The sender child; killed if the receiver gives up on it.
struct Sender(Child);

impl Sender {
    fn exited(&mut self) -> Result<bool> {
        let status = self.0.try_wait().context("cannot check on the sender")?;
        Ok(status.is_some())
    }

    fn finish(mut self) -> Result<()> {
        let status = self.0.wait().context("cannot wait for the sender")?;
        ensure!(status.success(), "the sender failed ({status}); see its error above");
        Ok(())
    }
}

impl Drop for Sender {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Removes the run's shared memory and socket files, on success or failure.
/// Created before the receiver's `Bus`, so it runs after the bus is gone.
struct Cleanup {
    setup: String,
    socket_dir: PathBuf,
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        if let Err(e) = bus::remove_stale(&self.setup) {
            eprintln!("bench bus: cannot remove shared memory of `{}`: {e}", self.setup);
        }
        // Removes the run directory only if nothing else is left in it.
        let _ = std::fs::remove_dir(bus::run_dir(&self.setup));
        let _ = std::fs::remove_dir_all(&self.socket_dir);
    }
}

/// What the receiver counted.
#[derive(Default)]
struct Tally {
    latency: LatencySamples,
    received: u64,
    warmup: u64,
}

impl Tally {
    fn record(&mut self, sequence: u64, send_ns: u64, receive_ns: u64) {
        if sequence < WARMUP {
            self.warmup += 1;
        } else {
            self.received += 1;
            let us = receive_ns.saturating_sub(send_ns) as f64 / 1e3;
            self.latency.record_us(us);
        }
    }

    fn result(&self, case: &Case) -> BusResult {
        let s = self.latency.summary();
        BusResult {
            transport: case.transport,
            receiver: case.receiver.as_str(),
            width: case.width,
            height: case.height,
            bytes: case.bytes(),
            messages: self.received,
            drops: (case.total() - WARMUP).saturating_sub(self.received),
            warmup_messages: self.warmup,
            p50_us: s.p50,
            p99_us: s.p99,
            max_us: s.max,
        }
    }
}

fn frame_bytes(width: u32, height: u32) -> usize {
    FrameHeader::new(width, height, PixelFormat::Rgb8).payload_len()
}

/// Messages one case sends, warm-up included; sender and receiver both
/// derive it from the same arguments.
fn total_messages(seconds: f64, rate_hz: f64) -> u64 {
    WARMUP + ((seconds * rate_hz).round() as u64).max(1)
}

fn topic(width: u32, height: u32) -> String {
    format!("bench/bus/{width}x{height}")
}

/// Writes the counter at both ends of the frame: cheap, yet the receiver can
/// tell that the whole frame arrived and that it is the one announced.
fn mark(frame: &mut [u8], counter: u64) {
    let n = frame.len();
    frame[..8].copy_from_slice(&counter.to_le_bytes());
    frame[n - 8..].copy_from_slice(&counter.to_le_bytes());
}

fn has_mark(frame: &[u8], len: usize, counter: u64) -> bool {
    let c = counter.to_le_bytes();
    frame.len() == len && frame[..8] == c && frame[len - 8..] == c
}

/// Runs the benchmark in this process (the receiver) against a child process
/// (the sender), prints a table or JSON to stdout.
pub fn run(opts: &BusBenchOptions) -> Result<()> {
    ensure!(opts.seconds > 0.0 && opts.rate_hz > 0.0, "bench bus: seconds and rate must be > 0");
    let setup = format!("bench-{}", std::process::id());
    let socket_dir = std::env::temp_dir().join(format!("foresight-{setup}"));
    let _cleanup = Cleanup { setup: setup.clone(), socket_dir: socket_dir.clone() };
    bus::remove_stale(&setup).with_context(|| format!("bench bus: cannot clear `{setup}`"))?;
    std::fs::create_dir_all(&socket_dir)
        .with_context(|| format!("bench bus: cannot create {}", socket_dir.display()))?;
    let exe = std::env::current_exe().context("bench bus: cannot find this program")?;
    let bus = Bus::open(&setup, "bench-receiver").context("bench bus: cannot join the bus")?;

    let mut results = Vec::new();
    for &receiver in &opts.receivers {
        for &(width, height) in &opts.sizes {
            ensure!(frame_bytes(width, height) >= 16, "bench bus: {width}x{height} is too small");
            for transport in ["iceoryx2", "uds"] {
                let socket = socket_dir.join(format!("{width}x{height}.sock"));
                let case = Case { transport, receiver, width, height, opts, exe: &exe, setup: &setup, socket };
                eprintln!(
                    "bench bus: {transport} {width}x{height} ({} bytes) at {} Hz for {} s, {} receiver",
                    case.bytes(),
                    opts.rate_hz,
                    opts.seconds,
                    receiver.as_str()
                );
                let tally = match transport {
                    "iceoryx2" => receive_iceoryx2(&bus, &case),
                    _ => receive_uds(&case),
                }
                .with_context(|| format!("bench bus: {transport} at {width}x{height}"))?;
                let r = tally.result(&case);
                eprintln!(
                    "  p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs; {} messages, {} drops",
                    r.p50_us, r.p99_us, r.max_us, r.messages, r.drops
                );
                results.push(r);
            }
        }
    }
    drop(bus);

    let ratio = |receiver: Receiver| {
        let p99 = |transport: &str| {
            results
                .iter()
                .find(|r| {
                    r.transport == transport && r.receiver == receiver.as_str() && (r.width, r.height) == (1920, 1080)
                })
                .map(|r| r.p99_us)
        };
        match (p99("uds"), p99("iceoryx2")) {
            (Some(uds), Some(ipc)) if ipc > 0.0 => Some(uds / ipc),
            _ => None,
        }
    };
    if opts.json {
        let out = serde_json::json!({
            "results": results,
            "rate_hz": opts.rate_hz,
            "seconds": opts.seconds,
            "ratio_p99_1080p": ratio(Receiver::Spin),
            "ratio_p99_1080p_wait": ratio(Receiver::Wait),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{:<9} {:<8} {:>10} {:>8} {:>8} {:>6} {:>9} {:>9} {:>9}",
        "transport", "receiver", "size", "bytes", "messages", "drops", "p50_us", "p99_us", "max_us"
    );
    for r in &results {
        let size = format!("{}x{}", r.width, r.height);
        println!(
            "{:<9} {:<8} {size:>10} {:>8} {:>8} {:>6} {:>9.1} {:>9.1} {:>9.1}",
            r.transport, r.receiver, r.bytes, r.messages, r.drops, r.p50_us, r.p99_us, r.max_us
        );
    }
    for &receiver in &opts.receivers {
        match ratio(receiver) {
            Some(x) => println!("1080p p99, {}ing receivers: uds / iceoryx2 = {x:.1}x", receiver.as_str()),
            None => println!("1080p p99, {}ing receivers: uds / iceoryx2 not measured", receiver.as_str()),
        }
    }
    Ok(())
}

fn receive_iceoryx2(bus: &Bus, case: &Case) -> Result<Tally> {
    // Subscriber and listener exist before the sender starts, so its first
    // message already has somewhere to go.
    let name = topic(case.width, case.height);
    let mut subscriber = bus.slice_subscriber::<FrameHeader>(&name).context("cannot create the subscriber")?;
    let wake = bus.wake_listener().context("cannot create the wake listener")?;
    let mut sender = case.spawn()?;
    let (total, len) = (case.total(), case.bytes());
    let deadline = now_ns() + ((total as f64 / case.opts.rate_hz + 10.0) * 1e9) as u64;
    let mut tally = Tally::default();
    let mut last = None::<u64>;
    let mut next_check = 0;
    while last.is_none_or(|s| s + 1 < total) {
        match case.receiver {
            Receiver::Wait => wake.wait(Duration::from_millis(100)),
            Receiver::Spin => std::hint::spin_loop(),
        }
        while let Some(sample) = subscriber.try_recv().context("cannot receive")? {
            let now = now_ns();
            let h = sample.header().header;
            ensure!(has_mark(sample.bytes(), len, h.sequence), "frame {} is wrong", h.sequence);
            tally.record(h.sequence, h.publish_ns, now);
            last = Some(h.sequence);
        }
        // What was not received by now counts as dropped. (Checked every
        // 10 ms: a syscall per spin would slow the spinning receiver.)
        let now = now_ns();
        if now >= next_check {
            next_check = now + 10_000_000;
            if sender.exited()? || now > deadline {
                break;
            }
        }
    }
    sender.finish()?;
    Ok(tally)
}

fn receive_uds(case: &Case) -> Result<Tally> {
    let _ = std::fs::remove_file(&case.socket);
    let listener =
        UnixListener::bind(&case.socket).with_context(|| format!("cannot listen on {}", case.socket.display()))?;
    // Accepts without blocking, so a sender that dies before it connects is noticed.
    listener.set_nonblocking(true).context("cannot set up the socket")?;
    let mut sender = case.spawn()?;
    let deadline = now_ns() + 10_000_000_000;
    let mut stream = loop {
        match listener.accept() {
            Ok((stream, _)) => break stream,
            Err(e) if e.kind() != ErrorKind::WouldBlock => return Err(e).context("cannot accept the sender"),
            Err(_) => {}
        }
        ensure!(!sender.exited()? && now_ns() < deadline, "the sender did not connect (exited or took over 10 s)");
        std::thread::sleep(Duration::from_millis(1));
    };
    // On Linux the accepted socket blocks: it does not inherit O_NONBLOCK.
    stream.set_read_timeout(Some(Duration::from_secs(5))).context("cannot set up the connection")?;
    stream.set_nonblocking(case.receiver == Receiver::Spin).context("cannot set up the connection")?;
    let spin = case.receiver == Receiver::Spin;

    let mut header = [0u8; UDS_HEADER];
    let mut payload = vec![0u8; case.bytes()];
    let mut tally = Tally::default();
    for _ in 0..case.total() {
        match read_exact(&mut stream, &mut header, spin) {
            Ok(()) => {}
            // The sender stopped early; what is missing counts as dropped.
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e).context("cannot read a message header"),
        }
        let field = |i: usize| u64::from_le_bytes(header[i * 8..i * 8 + 8].try_into().unwrap());
        let (sequence, send_ns, len) = (field(0), field(1), field(2) as usize);
        ensure!(len == payload.len(), "message {sequence} has {len} bytes");
        let what = || format!("cannot read frame {sequence}");
        read_exact(&mut stream, &mut payload, spin).with_context(what)?;
        let now = now_ns();
        ensure!(has_mark(&payload, len, sequence), "frame {sequence} is wrong");
        tally.record(sequence, send_ns, now);
    }
    drop(stream);
    sender.finish()?;
    let _ = std::fs::remove_file(&case.socket);
    Ok(tally)
}

/// `read_exact` that, on a non-blocking socket, spins until the bytes are there.
fn read_exact(stream: &mut UnixStream, buf: &mut [u8], spin: bool) -> std::io::Result<()> {
    if !spin {
        return stream.read_exact(buf);
    }
    let deadline = now_ns() + 5_000_000_000;
    let mut done = 0;
    while done < buf.len() {
        match stream.read(&mut buf[done..]) {
            Ok(0) => return Err(ErrorKind::UnexpectedEof.into()),
            Ok(n) => done += n,
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                if now_ns() > deadline {
                    return Err(ErrorKind::TimedOut.into());
                }
                std::hint::spin_loop();
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Entry point of the sender child: `foresight bench bus-sender --transport
/// iceoryx2|uds --width W --height H --rate R --seconds S --setup-name NAME
/// --socket PATH`.
pub fn sender(
    transport: &str,
    width: u32,
    height: u32,
    rate_hz: f64,
    seconds: f64,
    setup_name: &str,
    socket: &Path,
) -> Result<()> {
    let context = || format!("bench bus-sender: {transport} at {width}x{height}");
    let valid = seconds > 0.0 && rate_hz > 0.0 && frame_bytes(width, height) >= 16;
    ensure!(valid, "{}: bad seconds, rate or size", context());
    let total = total_messages(seconds, rate_hz);
    match transport {
        "iceoryx2" => send_iceoryx2(width, height, rate_hz, total, setup_name).with_context(context),
        "uds" => send_uds(frame_bytes(width, height), rate_hz, total, socket).with_context(context),
        other => bail!("bench bus-sender: unknown transport `{other}` (iceoryx2 or uds)"),
    }
}

fn send_iceoryx2(width: u32, height: u32, rate_hz: f64, total: u64, setup: &str) -> Result<()> {
    let bus = Bus::open(setup, "bench-sender").context("cannot join the bus")?;
    let bytes = frame_bytes(width, height);
    let name = topic(width, height);
    let mut publisher = bus.slice_publisher::<FrameHeader>(&name, bytes).context("cannot create the publisher")?;
    let mut ticker = Ticker::new(rate_hz);
    for counter in 0..total {
        ticker.wait();
        let header = FrameHeader::new(width, height, PixelFormat::Rgb8);
        // The frame already lives in shared memory: marking it is all that
        // handing it over takes, and handing over is what is measured.
        publisher
            .publish_with(header, bytes, |frame| mark(frame, counter))
            .with_context(|| format!("cannot publish frame {counter}"))?;
    }
    // A dropped publisher takes its unread samples with it; give the
    // receiver time to read the last ones.
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

fn send_uds(bytes: usize, rate_hz: f64, total: u64, socket: &Path) -> Result<()> {
    let mut stream = UnixStream::connect(socket).with_context(|| format!("cannot connect to {}", socket.display()))?;
    // A pattern, not zeros: untouched zero pages all map one cached page and
    // would make the copies look cheaper than a real frame's.
    let mut message = vec![0xa5u8; UDS_HEADER + bytes];
    message[16..24].copy_from_slice(&(bytes as u64).to_le_bytes());
    let mut ticker = Ticker::new(rate_hz);
    for counter in 0..total {
        ticker.wait();
        message[..8].copy_from_slice(&counter.to_le_bytes());
        mark(&mut message[UDS_HEADER..], counter);
        message[8..16].copy_from_slice(&now_ns().to_le_bytes());
        let what = || format!("cannot send frame {counter}");
        stream.write_all(&message).with_context(what)?;
    }
    stream.flush().context("cannot flush the socket")?;
    Ok(())
}
