//! How far the peer's monotonic clock is from ours, from ping exchanges.
//!
//! A ping leaves at our `t0`, the peer stamps its `t1` on arrival, the answer
//! lands at our `t3`. With the trip the same length both ways, the peer's
//! clock is ahead by `t1 - (t0 + t3) / 2`, and the error is at most half the
//! round trip. The estimate is the exchange with the shortest round trip
//! among the recent ones: queueing only ever lengthens a trip.

use std::collections::VecDeque;

/// Exchanges the estimate picks from (at 10 Hz pings: the last 3 s).
const WINDOW: usize = 30;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exchange {
    pub rtt_ns: u64,
    /// Peer clock minus ours.
    pub offset_ns: i64,
}

impl Exchange {
    pub fn new(t0: u64, t1_peer: u64, t3: u64) -> Self {
        let rtt_ns = t3.saturating_sub(t0);
        let mid = (t0 as i128 + t3 as i128) / 2;
        Exchange { rtt_ns, offset_ns: (t1_peer as i128 - mid) as i64 }
    }
}

#[derive(Debug, Default)]
pub struct ClockOffset {
    recent: VecDeque<Exchange>,
}

impl ClockOffset {
    pub fn add(&mut self, e: Exchange) {
        if self.recent.len() == WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back(e);
    }

    /// The exchange the estimate rests on; `None` before the first answer.
    pub fn best(&self) -> Option<Exchange> {
        self.recent.iter().min_by_key(|e| e.rtt_ns).copied()
    }

    /// Peer clock minus ours, ns (0 before the first answer).
    pub fn offset_ns(&self) -> i64 {
        self.best().map_or(0, |e| e.offset_ns)
    }

    /// The latest round trip, ns.
    pub fn last_rtt_ns(&self) -> Option<u64> {
        self.recent.back().map(|e| e.rtt_ns)
    }

    pub fn clear(&mut self) {
        self.recent.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_symmetric_trip_gives_the_offset_exactly() {
        // Peer 5 s ahead, 2 ms each way.
        let e = Exchange::new(1_000_000, 5_000_000_000 + 3_000_000, 5_000_000);
        assert_eq!(e, Exchange { rtt_ns: 4_000_000, offset_ns: 5_000_000_000 });
    }

    #[test]
    fn the_shortest_trip_wins_over_queued_ones() {
        let mut c = ClockOffset::default();
        let ahead = 3_000_000_000u64;
        // Answers queued on the way back skew the estimate; the quick one does not.
        for (t0, out, back) in [
            (0u64, 1_000_000u64, 11_000_000u64),
            (20_000_000, 1_000_000, 1_000_000),
            (40_000_000, 1_000_000, 9_000_000),
        ] {
            c.add(Exchange::new(t0, t0 + out + ahead, t0 + out + back));
        }
        assert_eq!(c.offset_ns(), ahead as i64);
        assert_eq!(c.last_rtt_ns(), Some(10_000_000));
    }
}
