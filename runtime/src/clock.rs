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
/// When a tick is late by more than a period, the missed ticks are skipped
/// (the schedule keeps its phase) instead of fired in a burst.
pub struct Ticker {
    period_ns: u64,
    next_ns: u64,
}

impl Ticker {
    pub fn new(rate_hz: f64) -> Self {
        let period_ns = (1e9 / rate_hz).round() as u64;
        Self { period_ns, next_ns: now_ns() }
    }

    /// Ticks on the machine's grid: at `k·period + phase·period` of
    /// `CLOCK_MONOTONIC`, so loops at one rate in different processes tick
    /// together (every camera of a setup captures at the same instants).
    /// `phase` in [0, 1): a consumer at 0.5 runs half a period after them.
    pub fn aligned(rate_hz: f64, phase: f64) -> Self {
        let period_ns = (1e9 / rate_hz).round() as u64;
        let offset = (phase.rem_euclid(1.0) * period_ns as f64) as u64;
        let now = now_ns();
        let mut next_ns = now - now % period_ns + offset;
        if next_ns < now {
            next_ns += period_ns;
        }
        Self { period_ns, next_ns }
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
            // Skip the missed ticks, keeping the schedule's phase.
            self.next_ns += ((now - self.next_ns) / self.period_ns + 1) * self.period_ns;
        }
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_tickers_share_the_grid_and_keep_it_after_a_stall() {
        let period = 10_000_000;
        let mut a = Ticker::aligned(100.0, 0.0);
        std::thread::sleep(std::time::Duration::from_millis(3));
        let b = Ticker::aligned(100.0, 0.0);
        let h = Ticker::aligned(100.0, 0.5);
        assert_eq!(a.next_ns() % period, 0);
        assert_eq!(b.next_ns() % period, 0);
        assert_eq!(h.next_ns() % period, period / 2);
        a.wait();
        // A stall of several periods: the next tick is still on the grid.
        std::thread::sleep(std::time::Duration::from_millis(35));
        let due = a.wait();
        assert_eq!(due % period, 0);
        assert_eq!(a.next_ns() % period, 0);
        assert!(a.next_ns() > now_ns(), "missed ticks are skipped, not fired");
    }
}
