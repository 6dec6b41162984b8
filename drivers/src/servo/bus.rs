//! One serial port and every motor on it: instruction out, the replies
//! asked for in, with a deadline, and counters of what went by.
//!
//! Every motor of an arm shares one half-duplex line, so a transaction is
//! strictly request → replies; `sync_read` asks all motors in one packet and
//! reads their replies in turn, `sync_write` sets all goals in one packet that
//! no motor answers.

use std::io::{Read, Write};
use std::path::Path;
use std::time::{Duration, Instant};

use super::{dynamixel, feetech, PacketError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// Dynamixel Protocol 2.0.
    Dynamixel,
    /// Feetech SCS/STS.
    Feetech,
}

/// A control-table field: address and size in bytes.
pub type Field = (u16, u8);

impl Protocol {
    /// The fields every arm uses, in the protocol's own table.
    pub fn torque_enable(self) -> Field {
        match self {
            Protocol::Dynamixel => dynamixel::table::TORQUE_ENABLE,
            Protocol::Feetech => (feetech::table::TORQUE_ENABLE.0.into(), 1),
        }
    }

    pub fn goal_position(self) -> Field {
        match self {
            Protocol::Dynamixel => dynamixel::table::GOAL_POSITION,
            Protocol::Feetech => (feetech::table::GOAL_POSITION.0.into(), 2),
        }
    }

    pub fn present_position(self) -> Field {
        match self {
            Protocol::Dynamixel => dynamixel::table::PRESENT_POSITION,
            Protocol::Feetech => (feetech::table::PRESENT_POSITION.0.into(), 2),
        }
    }

    pub fn model_number(self) -> Field {
        match self {
            Protocol::Dynamixel => dynamixel::table::MODEL_NUMBER,
            Protocol::Feetech => (feetech::table::MODEL_NUMBER.0.into(), 2),
        }
    }

    /// A little-endian field's bytes as a signed value: two's complement
    /// (Dynamixel) or sign-magnitude with `sign_bit` (Feetech).
    pub fn signed(self, bytes: &[u8], sign_bit: u32) -> i64 {
        let mut b = [0u8; 8];
        b[..bytes.len()].copy_from_slice(bytes);
        let raw = i64::from_le_bytes(b);
        match self {
            Protocol::Dynamixel => {
                let shift = 64 - 8 * bytes.len() as u32;
                (raw << shift) >> shift
            }
            Protocol::Feetech => i64::from(feetech::from_sign_magnitude(raw as u16, sign_bit)),
        }
    }

    /// The raw value a signed position goes out as: itself (Dynamixel), or
    /// sign-magnitude with bit 15, clamped to what 15 bits hold (Feetech).
    pub fn position_raw(self, ticks: i64) -> i64 {
        match self {
            Protocol::Dynamixel => ticks,
            Protocol::Feetech => {
                let clamped = ticks.clamp(-32767, 32767) as i32;
                i64::from(feetech::to_sign_magnitude(clamped, feetech::table::SIGN_BIT_POSITION).expect("clamped"))
            }
        }
    }
}

/// Traffic on one bus since it opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ServoCounters {
    pub packets_out: u64,
    pub packets_in: u64,
    pub bytes_out: u64,
    pub bytes_in: u64,
    /// Replies that did not come before their deadline.
    pub timeouts: u64,
    pub checksum_errors: u64,
    /// Replies whose error byte was set (an instruction error or a hardware alert).
    pub error_statuses: u64,
}

fn io_hint(e: &std::io::Error) -> &'static str {
    // The tty is there but nothing is behind it any more (a USB adapter
    // unplugged reads EIO or ENODEV; a closed pty writes EPIPE).
    use nix::errno::Errno;
    let gone = [Errno::EIO, Errno::ENXIO, Errno::ENODEV, Errno::EPIPE].map(|e| e as i32);
    let by_kind = matches!(e.kind(), std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::NotConnected);
    if by_kind || e.raw_os_error().is_some_and(|code| gone.contains(&code)) {
        " (the port is gone: adapter unplugged or powered off?)"
    } else {
        ""
    }
}

fn open_hint(e: &serialport::Error) -> &'static str {
    match e.kind {
        serialport::ErrorKind::NoDevice | serialport::ErrorKind::Io(std::io::ErrorKind::NotFound) => {
            " (is the adapter plugged in? `ls /dev/serial/by-id/` lists the ones that are)"
        }
        serialport::ErrorKind::Io(std::io::ErrorKind::PermissionDenied) => {
            " (add yourself to the `dialout` group, then log in again)"
        }
        _ => "",
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("{port}: {source}{}", io_hint(source))]
    Io { port: String, source: std::io::Error },
    #[error("{port}: cannot open: {reason}{}", open_hint(reason))]
    Open { port: String, reason: serialport::Error },
    #[error("{port}: motor {id} did not answer within {ms:.1} ms")]
    Timeout { port: String, id: u8, ms: f64 },
    #[error("{port}: {source}")]
    Packet { port: String, source: PacketError },
    #[error("{port}: motor {got} answered where motor {want} was expected")]
    WrongMotor { port: String, want: u8, got: u8 },
    #[error("{port}: motor {id} reports {what}")]
    Status { port: String, id: u8, what: String },
    #[error("{port}: address {address} does not fit a Feetech packet (0–255)")]
    Address { port: String, address: u16 },
}

/// A reply's data and whether the motor raised its error flag with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    pub id: u8,
    pub data: Vec<u8>,
    /// Dynamixel: the alert bit (read the hardware error status); Feetech: the error bits.
    pub error: u8,
}

pub struct ServoBus {
    port: Box<dyn serialport::SerialPort>,
    path: String,
    protocol: Protocol,
    baud: u32,
    rx: Vec<u8>,
    /// Fixed part of a reply's deadline, beyond its bytes' time on the wire.
    pub reply_timeout: Duration,
    counters: ServoCounters,
}

impl ServoBus {
    /// Opens `path` (8N1, raw) at `baud` and sets the adapter's latency
    /// timer to 1 ms where it has one (FTDI, as the U2D2); says so when it
    /// cannot.
    pub fn open(path: &Path, baud: u32, protocol: Protocol) -> Result<Self, BusError> {
        let name = path.display().to_string();
        let port = serialport::new(&name, baud)
            .timeout(Duration::from_millis(1))
            .open()
            .map_err(|reason| BusError::Open { port: name.clone(), reason })?;
        low_latency(path);
        Ok(Self {
            port,
            path: name,
            protocol,
            baud,
            rx: Vec::with_capacity(512),
            reply_timeout: Duration::from_millis(10),
            counters: ServoCounters::default(),
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn protocol(&self) -> Protocol {
        self.protocol
    }

    pub fn counters(&self) -> ServoCounters {
        self.counters
    }

    /// The model number motor `id` answers a ping with.
    pub fn ping(&mut self, id: u8) -> Result<u16, BusError> {
        match self.protocol {
            Protocol::Dynamixel => {
                let r = self.transact(&dynamixel::ping(id), &[id], 3)?.remove(0);
                Ok(u16::from_le_bytes([r.data[0], r.data.get(1).copied().unwrap_or(0)]))
            }
            Protocol::Feetech => {
                self.transact(&feetech::ping(id), &[id], 0)?;
                let r = self.read(id, Protocol::Feetech.model_number())?;
                Ok(u16::from_le_bytes([r[0], r[1]]))
            }
        }
    }

    pub fn read(&mut self, id: u8, field: Field) -> Result<Vec<u8>, BusError> {
        let packet = match self.protocol {
            Protocol::Dynamixel => dynamixel::read(id, field),
            Protocol::Feetech => feetech::read(id, (self.address(field.0)?, field.1)),
        };
        Ok(self.transact(&packet, &[id], field.1 as usize)?.remove(0).data)
    }

    /// Writes `value`'s low bytes to one motor and waits for its reply.
    pub fn write(&mut self, id: u8, field: Field, value: i64) -> Result<(), BusError> {
        let packet = match self.protocol {
            Protocol::Dynamixel => dynamixel::write(id, field, value),
            Protocol::Feetech => feetech::write(id, (self.address(field.0)?, field.1), value as u32),
        };
        self.transact(&packet, &[id], 0).map(|_| ())
    }

    /// `field` of every motor in `ids`, in one round trip.
    pub fn sync_read(&mut self, field: Field, ids: &[u8]) -> Result<Vec<Reply>, BusError> {
        let packet = match self.protocol {
            Protocol::Dynamixel => dynamixel::sync_read(field, ids),
            Protocol::Feetech => feetech::sync_read((self.address(field.0)?, field.1), ids),
        };
        self.transact(&packet, ids, field.1 as usize)
    }

    /// `field` of every motor, in one packet nobody answers.
    pub fn sync_write(&mut self, field: Field, values: &[(u8, i64)]) -> Result<(), BusError> {
        let packet = match self.protocol {
            Protocol::Dynamixel => dynamixel::sync_write(field, values),
            Protocol::Feetech => {
                let raw: Vec<(u8, u32)> = values.iter().map(|&(id, v)| (id, v as u32)).collect();
                feetech::sync_write((self.address(field.0)?, field.1), &raw)
            }
        };
        self.send(&packet)
    }

    fn address(&self, address: u16) -> Result<u8, BusError> {
        u8::try_from(address).map_err(|_| BusError::Address { port: self.path.clone(), address })
    }

    fn send(&mut self, packet: &[u8]) -> Result<(), BusError> {
        // What is left from an earlier, failed transaction is not an answer to this one.
        self.rx.clear();
        let _ = self.port.clear(serialport::ClearBuffer::Input);
        self.port.write_all(packet).and_then(|()| self.port.flush()).map_err(|e| self.io(e))?;
        self.counters.packets_out += 1;
        self.counters.bytes_out += packet.len() as u64;
        Ok(())
    }

    /// Sends `packet`, then reads one reply from each of `ids`, in order.
    /// After a failure the line is drained until it is quiet, so that the
    /// rest of this transaction's replies are not read as the next one's.
    fn transact(&mut self, packet: &[u8], ids: &[u8], data_len: usize) -> Result<Vec<Reply>, BusError> {
        let result = self.try_transact(packet, ids, data_len);
        if result.is_err() {
            self.drain_until_quiet();
        }
        result
    }

    fn drain_until_quiet(&mut self) {
        let quiet = Duration::from_micros(1000).max(Duration::from_secs_f64(32.0 * 10.0 / self.baud as f64));
        let _ = self.port.set_timeout(quiet);
        let mut chunk = [0u8; 256];
        let give_up = Instant::now() + Duration::from_millis(50);
        while Instant::now() < give_up {
            match self.port.read(&mut chunk) {
                Ok(n) if n > 0 => self.counters.bytes_in += n as u64,
                _ => break,
            }
        }
        self.rx.clear();
    }

    fn try_transact(&mut self, packet: &[u8], ids: &[u8], data_len: usize) -> Result<Vec<Reply>, BusError> {
        self.send(packet)?;
        // The request's and the replies' bytes on the wire (10 bits each), plus the fixed margin.
        let reply_bytes = ids.len() * (data_len + 12);
        let wire = Duration::from_secs_f64((packet.len() + reply_bytes) as f64 * 10.0 / self.baud as f64);
        let budget = wire + self.reply_timeout;
        let deadline = Instant::now() + budget;
        let mut out = Vec::with_capacity(ids.len());
        for &want in ids {
            let status = self.next_status(want, deadline, budget)?;
            if status.id != want {
                // A motor later in the list answering in this one's turn: this one is silent.
                if ids.contains(&status.id) {
                    self.counters.timeouts += 1;
                    return Err(BusError::Timeout {
                        port: self.path.clone(),
                        id: want,
                        ms: budget.as_secs_f64() * 1e3,
                    });
                }
                return Err(BusError::WrongMotor { port: self.path.clone(), want, got: status.id });
            }
            if status.error != 0 {
                self.counters.error_statuses += 1;
                if let Some(what) = self.instruction_error(status.error) {
                    return Err(BusError::Status { port: self.path.clone(), id: want, what: what.into() });
                }
            }
            out.push(status);
        }
        Ok(out)
    }

    /// An error byte that means the instruction failed (not a hardware alert,
    /// which comes with valid data and is the caller's to look into).
    fn instruction_error(&self, error: u8) -> Option<&'static str> {
        match self.protocol {
            Protocol::Dynamixel => dynamixel::Status { id: 0, error, params: Vec::new() }.instruction_error(),
            Protocol::Feetech => None,
        }
    }

    fn next_status(&mut self, want: u8, deadline: Instant, budget: Duration) -> Result<Reply, BusError> {
        let mut chunk = [0u8; 256];
        loop {
            let decoded = match self.protocol {
                Protocol::Dynamixel => {
                    dynamixel::decode_status(&self.rx).map(|s| s.map(|(s, n)| ((s.id, s.error, s.params), n)))
                }
                Protocol::Feetech => {
                    feetech::decode_status(&self.rx).map(|s| s.map(|(s, n)| ((s.id, s.error, s.params), n)))
                }
            };
            match decoded {
                Ok(Some(((id, error, data), used))) => {
                    self.rx.drain(..used);
                    self.counters.packets_in += 1;
                    return Ok(Reply { id, data, error });
                }
                Ok(None) => {}
                Err(e) => {
                    if matches!(e, PacketError::Checksum { .. }) {
                        self.counters.checksum_errors += 1;
                    }
                    let start = match self.protocol {
                        Protocol::Dynamixel => dynamixel::header_at(&self.rx),
                        Protocol::Feetech => feetech::header_at(&self.rx),
                    };
                    self.rx.drain(..start.map_or(self.rx.len(), |s| s + 1));
                    return Err(BusError::Packet { port: self.path.clone(), source: e });
                }
            }
            let now = Instant::now();
            if now >= deadline {
                self.counters.timeouts += 1;
                let ms = budget.as_secs_f64() * 1e3;
                return Err(BusError::Timeout { port: self.path.clone(), id: want, ms });
            }
            let _ = self.port.set_timeout((deadline - now).max(Duration::from_micros(100)));
            match self.port.read(&mut chunk) {
                Ok(n) => {
                    self.counters.bytes_in += n as u64;
                    self.rx.extend_from_slice(&chunk[..n]);
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => return Err(self.io(e)),
            }
        }
    }

    fn io(&self, source: std::io::Error) -> BusError {
        BusError::Io { port: self.path.clone(), source }
    }
}

/// FTDI adapters (the U2D2 among them) hold received bytes for 16 ms by
/// default, longer than a whole control period: set their latency timer to
/// 1 ms, or say how.
fn low_latency(path: &Path) {
    let resolved = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let Some(name) = resolved.file_name().and_then(|n| n.to_str()) else { return };
    let timer = Path::new("/sys/bus/usb-serial/devices").join(name).join("latency_timer");
    let Ok(text) = std::fs::read_to_string(&timer) else {
        tracing::debug!("{}: no latency timer (not a USB serial adapter)", path.display());
        return;
    };
    if text.trim() == "1" {
        return;
    }
    match std::fs::write(&timer, "1") {
        Ok(()) => tracing::info!("{}: latency timer {} ms → 1 ms", path.display(), text.trim()),
        Err(e) => tracing::warn!(
            "{}: the adapter holds replies for {} ms ({e}); run `echo 1 | sudo tee {}`",
            path.display(),
            text.trim(),
            timer.display()
        ),
    }
}
