//! A simulated chain of servos behind a pseudo-terminal, for tests and for
//! trying a setup without hardware: the driver opens the pty's other end as
//! it would `/dev/ttyUSB0`, and the motors here answer in the real protocol.
//! Each motor keeps a control table; with torque on, its present position
//! moves toward the goal at a limited speed. Faults on demand: a motor that
//! stops answering, a hardware error, a burst of corrupted replies.

use std::io::{Read, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::bus::Protocol;
use super::{dynamixel, feetech};

/// One simulated motor.
#[derive(Debug, Clone)]
pub struct SimMotor {
    pub id: u8,
    pub model_number: u16,
    /// Present position, ticks.
    pub position: f64,
    /// Fastest move toward the goal, ticks per second.
    pub speed: f64,
    /// Stops answering (an unplugged cable, a dead motor).
    pub silent: bool,
    /// Dynamixel: hardware error status bits (reported with the alert bit);
    /// Feetech: the status error bits.
    pub hardware_error: u8,
    table: Vec<u8>,
}

impl SimMotor {
    pub fn new(id: u8, model_number: u16, position: f64) -> Self {
        let mut m =
            Self { id, model_number, position, speed: 4096.0, silent: false, hardware_error: 0, table: vec![0; 256] };
        m.table[..2].copy_from_slice(&model_number.to_le_bytes());
        m
    }

    fn field(&self, address: usize, size: usize) -> Vec<u8> {
        (address..address + size).map(|a| self.table.get(a).copied().unwrap_or(0)).collect()
    }

    /// Bytes of the control table (what a test checks the driver wrote).
    pub fn read_field(&self, address: usize, size: usize) -> Vec<u8> {
        self.field(address, size)
    }

    /// Sets bytes of the control table (a fault a test stages).
    pub fn set_field(&mut self, address: usize, bytes: &[u8]) {
        self.set(address, bytes);
    }

    fn set(&mut self, address: usize, bytes: &[u8]) {
        for (k, b) in bytes.iter().enumerate() {
            if let Some(slot) = self.table.get_mut(address + k) {
                *slot = *b;
            }
        }
    }
}

/// Where each protocol keeps what the simulation reads and writes.
struct Layout {
    torque: usize,
    goal: (usize, usize),
    present: (usize, usize),
    model: usize,
}

fn layout(protocol: Protocol) -> Layout {
    let at = |(address, size): (u16, u8)| (address as usize, size as usize);
    Layout {
        torque: at(protocol.torque_enable()).0,
        goal: at(protocol.goal_position()),
        present: at(protocol.present_position()),
        model: at(protocol.model_number()).0,
    }
}

/// What a test changes while the chain runs.
pub struct ChainControl {
    pub motors: Vec<SimMotor>,
    /// The next this many replies go out with a wrong checksum.
    pub corrupt_replies: usize,
}

pub struct SimulatedChain {
    path: PathBuf,
    control: Arc<Mutex<ChainControl>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    // Kept open so the pty stays up between the driver's opens.
    _slave: OwnedFd,
}

impl SimulatedChain {
    /// Starts `motors` on a new pty; [`Self::path`] is the port to open.
    pub fn start(protocol: Protocol, motors: Vec<SimMotor>) -> std::io::Result<Self> {
        let pty = nix::pty::openpty(None, None).map_err(std::io::Error::from)?;
        // Raw from the start: no echo, no line editing, no newline translation.
        let mut t = nix::sys::termios::tcgetattr(&pty.slave).map_err(std::io::Error::from)?;
        nix::sys::termios::cfmakeraw(&mut t);
        nix::sys::termios::tcsetattr(&pty.slave, nix::sys::termios::SetArg::TCSANOW, &t)
            .map_err(std::io::Error::from)?;
        let path = std::fs::read_link(format!("/proc/self/fd/{}", pty.slave.as_raw_fd()))?;
        let layout = layout(protocol);
        let mut motors = motors;
        // The goal register starts as a motor's does after a session: at
        // whatever a test put there (0 unless told), not where the motor is.
        for m in &mut motors {
            let model = m.model_number.to_le_bytes();
            m.set(layout.model, &model);
        }
        let control = Arc::new(Mutex::new(ChainControl { motors, corrupt_replies: 0 }));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (control, stop) = (control.clone(), stop.clone());
            let master = std::fs::File::from(pty.master);
            std::thread::Builder::new()
                .name("servo-sim".into())
                .spawn(move || serve(protocol, master, &control, &stop))?
        };
        Ok(Self { path, control, stop, thread: Some(thread), _slave: pty.slave })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Changes the chain while it runs (faults, positions).
    pub fn with<R>(&self, f: impl FnOnce(&mut ChainControl) -> R) -> R {
        f(&mut self.control.lock().unwrap())
    }

    /// The adapter is unplugged: the chain stops and its end of the pty
    /// closes, so the port fails every read and write from now on (EIO).
    pub fn vanish(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    /// The chain's state, for a thread that stages faults over time.
    pub fn shared(&self) -> Arc<Mutex<ChainControl>> {
        self.control.clone()
    }
}

impl Drop for SimulatedChain {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn encode_position(protocol: Protocol, ticks: i64, size: usize) -> Vec<u8> {
    protocol.position_raw(ticks).to_le_bytes()[..size].to_vec()
}

fn decode_position(protocol: Protocol, bytes: &[u8]) -> i64 {
    protocol.signed(bytes, feetech::table::SIGN_BIT_POSITION)
}

fn serve(protocol: Protocol, mut master: std::fs::File, control: &Mutex<ChainControl>, stop: &AtomicBool) {
    let layout = layout(protocol);
    let mut rx: Vec<u8> = Vec::new();
    let mut buf = [0u8; 512];
    let mut last = Instant::now();
    let fd = master.as_raw_fd();
    while !stop.load(Ordering::SeqCst) {
        // Wait up to 2 ms for bytes, then move the motors either way.
        let mut fds = [nix::poll::PollFd::new(
            // SAFETY: `master` outlives this borrow; the fd is only polled here.
            unsafe { std::os::fd::BorrowedFd::borrow_raw(fd) },
            nix::poll::PollFlags::POLLIN,
        )];
        let ready = nix::poll::poll(&mut fds, nix::poll::PollTimeout::from(2u8)).unwrap_or(0);
        if ready > 0 {
            match master.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => rx.extend_from_slice(&buf[..n]),
                // EIO: no one has the port open just now.
                Err(_) => std::thread::sleep(Duration::from_millis(2)),
            }
        }
        let now = Instant::now();
        let dt = (now - last).as_secs_f64();
        last = now;
        let mut c = control.lock().unwrap();
        for m in &mut c.motors {
            if m.table[layout.torque] != 0 {
                let goal = decode_position(protocol, &m.field(layout.goal.0, layout.goal.1)) as f64;
                let step = (goal - m.position).clamp(-m.speed * dt, m.speed * dt);
                m.position += step;
            }
            let present = encode_position(protocol, m.position.round() as i64, layout.present.1);
            m.set(layout.present.0, &present);
        }
        while let Some((packet, used)) = next_instruction(protocol, &rx) {
            rx.drain(..used);
            for mut reply in answer(protocol, &mut c.motors, &packet) {
                if c.corrupt_replies > 0 {
                    c.corrupt_replies -= 1;
                    let last = reply.len() - 1;
                    reply[last] ^= 0x5A;
                }
                let _ = master.write_all(&reply);
            }
        }
    }
}

/// The next whole instruction packet in `rx` (corrupt ones skipped).
fn next_instruction(protocol: Protocol, rx: &[u8]) -> Option<(dynamixel::Packet, usize)> {
    let mut offset = 0;
    loop {
        let rest = &rx[offset..];
        let decoded = match protocol {
            Protocol::Dynamixel => dynamixel::decode(rest),
            Protocol::Feetech => feetech::decode_status(rest)
                .map(|p| p.map(|(s, n)| (dynamixel::Packet { id: s.id, instruction: s.error, params: s.params }, n))),
        };
        match decoded {
            Ok(Some((p, n))) => return Some((p, offset + n)),
            Ok(None) => return None,
            Err(_) => {
                let start = match protocol {
                    Protocol::Dynamixel => dynamixel::header_at(rest),
                    Protocol::Feetech => feetech::header_at(rest),
                }?;
                offset += start + 1;
            }
        }
    }
}

fn status(protocol: Protocol, m: &SimMotor, data: &[u8]) -> Vec<u8> {
    match protocol {
        Protocol::Dynamixel => dynamixel::status(m.id, if m.hardware_error != 0 { 0x80 } else { 0 }, data),
        Protocol::Feetech => feetech::status(m.id, m.hardware_error, data),
    }
}

/// The replies a chain sends to one instruction.
fn answer(protocol: Protocol, motors: &mut [SimMotor], p: &dynamixel::Packet) -> Vec<Vec<u8>> {
    // The params open with the address (2 bytes in Dynamixel, 1 in Feetech),
    // then the size (likewise) or, for a write, the data.
    let wide = protocol == Protocol::Dynamixel;
    let byte = |k: usize| p.params.get(k).copied().unwrap_or(0) as usize;
    let (address, size, head, data_at) = match wide {
        true => (byte(0) | byte(1) << 8, byte(2) | byte(3) << 8, 4, 2),
        false => (byte(0), byte(1), 2, 1),
    };
    let alive = |m: &&mut SimMotor| !m.silent;
    let mut out = Vec::new();
    match p.instruction {
        0x01 => {
            for m in motors.iter_mut().filter(alive).filter(|m| m.id == p.id) {
                let data = if wide { m.field(0, 3) } else { Vec::new() };
                out.push(status(protocol, m, &data));
            }
        }
        0x02 => {
            for m in motors.iter_mut().filter(alive).filter(|m| m.id == p.id) {
                let data = m.field(address, size);
                out.push(status(protocol, m, &data));
            }
        }
        0x03 => {
            for m in motors.iter_mut().filter(|m| m.id == p.id) {
                m.set(address, &p.params[data_at.min(p.params.len())..]);
                if !m.silent {
                    out.push(status(protocol, m, &[]));
                }
            }
        }
        0x82 => {
            // Replies in the order asked.
            for &id in p.params.get(head..).unwrap_or(&[]) {
                if let Some(m) = motors.iter_mut().filter(alive).find(|m| m.id == id) {
                    let data = m.field(address, size);
                    out.push(status(protocol, m, &data));
                }
            }
        }
        0x83 => {
            for entry in p.params.get(head..).unwrap_or(&[]).chunks_exact(size + 1) {
                if let Some(m) = motors.iter_mut().find(|m| m.id == entry[0]) {
                    m.set(address, &entry[1..]);
                }
            }
        }
        _ => {}
    }
    out
}
