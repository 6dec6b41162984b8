//! How often a dead node may be started again: at most `max` restarts
//! within any `window` (systemd's `StartLimitBurst` over
//! `StartLimitIntervalSec`, an OTP supervisor's intensity over its period).
//! A node that crashes now and then over an operator's hours-long session
//! keeps coming back; one that crashes in a loop ends the run.

use std::collections::VecDeque;

#[derive(Debug, Clone)]
pub struct RestartBudget {
    max: u32,
    window_ns: u64,
    /// Times of the restarts still inside the window, oldest first.
    recent: VecDeque<u64>,
    total: u32,
}

impl RestartBudget {
    pub fn new(max: u32, window_s: f64) -> Self {
        Self { max, window_ns: (window_s.max(0.0) * 1e9) as u64, recent: VecDeque::new(), total: 0 }
    }

    /// Whether a restart at `now_ns` is within the budget; if it is, it is counted.
    pub fn try_take(&mut self, now_ns: u64) -> bool {
        while self.recent.front().is_some_and(|&t| now_ns.saturating_sub(t) >= self.window_ns) {
            self.recent.pop_front();
        }
        if self.recent.len() as u32 >= self.max {
            return false;
        }
        self.recent.push_back(now_ns);
        self.total += 1;
        true
    }

    /// Restarts inside the window that ends at the last one taken.
    pub fn in_window(&self) -> u32 {
        self.recent.len() as u32
    }

    /// Restarts over the whole run.
    pub fn total(&self) -> u32 {
        self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn allows_max_within_a_window_and_more_once_it_has_passed() {
        let mut b = RestartBudget::new(3, 60.0);
        assert!(b.try_take(0) && b.try_take(10 * S) && b.try_take(20 * S));
        assert!(!b.try_take(30 * S), "a fourth within 60 s");
        assert_eq!((b.in_window(), b.total()), (3, 3));
        // The first restart leaves the window at 60 s: room for one more.
        assert!(b.try_take(60 * S));
        assert!(!b.try_take(61 * S));
        // Spread out, restarts never run out: 11 over 10 minutes.
        let mut b = RestartBudget::new(3, 60.0);
        assert!((0..11).all(|k| b.try_take(k * 55 * S)));
        assert_eq!(b.total(), 11);
    }

    #[test]
    fn zero_means_never() {
        let mut b = RestartBudget::new(0, 60.0);
        assert!(!b.try_take(0));
        assert_eq!(b.total(), 0);
    }
}
