//! One clock for every process: `CLOCK_MONOTONIC` is shared by all processes
//! on a Linux machine, so a timestamp taken in the camera node can be compared
//! with the receive time in the window.

/// Nanoseconds on the system-wide monotonic clock.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Seconds from `start_ns` to `t_ns` on the monotonic clock (0 before the start).
pub fn seconds_since(start_ns: u64, t_ns: u64) -> f64 {
    t_ns.saturating_sub(start_ns) as f64 / 1e9
}

/// Sleeps until the monotonic clock reads `deadline_ns` (returns at once if past).
pub fn sleep_until_ns(deadline_ns: u64) {
    let now = now_ns();
    if deadline_ns > now {
        std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
    }
}

/// A fixed-rate loop that does not drift: tick `k` is due at `start + k·period`.
/// When a tick is late by more than a period, the schedule restarts from now
/// instead of firing a burst of catch-up ticks.
pub struct Ticker {
    period_ns: u64,
    next_ns: u64,
}

impl Ticker {
    pub fn new(rate_hz: f64) -> Self {
        let period_ns = (1e9 / rate_hz).round() as u64;
        Self { period_ns, next_ns: now_ns() }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Like [`Ticker::wait`], but sleeps only until shortly before the tick
    /// and spins the rest: for simulated devices whose clock other code
    /// measures (a sleep can overshoot by a millisecond on a busy machine).
    pub fn wait_precise(&mut self) -> u64 {
        const SPIN_NS: u64 = 300_000;
        sleep_until_ns(self.next_ns.saturating_sub(SPIN_NS));
        while now_ns() < self.next_ns {
            std::hint::spin_loop();
        }
        self.advance()
    }

    /// When the next tick is due.
    pub fn next_ns(&self) -> u64 {
        self.next_ns
    }

    /// Waits for the next tick and returns its scheduled time.
    pub fn wait(&mut self) -> u64 {
        sleep_until_ns(self.next_ns);
        self.advance()
    }

    /// Moves the schedule on by one tick; returns the tick just due.
    fn advance(&mut self) -> u64 {
        let due = self.next_ns;
        self.next_ns += self.period_ns;
        let now = now_ns();
        if now > self.next_ns + self.period_ns {
            self.next_ns = now + self.period_ns;
        }
        due
    }
}
