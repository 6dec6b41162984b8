//! Counting what a subscriber sees: messages, sequence gaps (drops) and
//! latencies, turned into the numbers a run's report shows.

use std::collections::HashMap;

/// Detects gaps in per-publisher sequence numbers.
///
/// Keyed by publisher id: a restarted node is a new publisher whose sequence
/// starts at 0 again, which is not a drop.
#[derive(Debug, Default, Clone)]
pub struct SequenceTracker {
    last: HashMap<u128, u64>,
    drops: u64,
}

impl SequenceTracker {
    /// Records `sequence` from `publisher` and returns how many messages were
    /// lost between it and the previous one.
    pub fn observe(&mut self, publisher: u128, sequence: u64) -> u64 {
        let gap = match self.last.insert(publisher, sequence) {
            Some(prev) if sequence > prev => sequence - prev - 1,
            // Repeated or older sequence from the same publisher: not a drop.
            _ => 0,
        };
        self.drops += gap;
        gap
    }

    pub fn drops(&self) -> u64 {
        self.drops
    }

    pub fn publishers(&self) -> usize {
        self.last.len()
    }
}

/// Exact percentiles over a bounded number of samples (µs).
#[derive(Debug, Clone)]
pub struct LatencySamples {
    samples: Vec<f64>,
    count: u64,
    /// Keep one sample in this many; doubles whenever the buffer fills, so a
    /// long run is thinned uniformly instead of keeping only its start.
    keep_every: u64,
}

const MAX_SAMPLES: usize = 1 << 20;

impl Default for LatencySamples {
    fn default() -> Self {
        Self { samples: Vec::new(), count: 0, keep_every: 1 }
    }
}

impl LatencySamples {
    pub fn record_us(&mut self, us: f64) {
        self.count += 1;
        if !self.count.is_multiple_of(self.keep_every) {
            return;
        }
        if self.samples.len() >= MAX_SAMPLES {
            let mut i = 0;
            self.samples.retain(|_| {
                i += 1;
                i % 2 == 0
            });
            self.keep_every *= 2;
        }
        self.samples.push(us);
    }

    pub fn len(&self) -> u64 {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn summary(&self) -> LatencySummary {
        let mut v = self.samples.clone();
        v.sort_by(|a, b| a.total_cmp(b));
        LatencySummary { p50: percentile(&v, 0.50), p99: percentile(&v, 0.99), max: v.last().copied().unwrap_or(0.0) }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LatencySummary {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// Nearest-rank percentile of sorted values; 0 for none.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Linearly interpolated quantile of sorted values (NumPy's default, which
/// LeRobot's dataset statistics use); 0 for none.
pub fn interpolated_quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_are_drops_restarts_are_not() {
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(1, 0), 0);
        assert_eq!(t.observe(1, 1), 0);
        assert_eq!(t.observe(1, 4), 2);
        // A second publisher (the restarted node) starts from 0.
        assert_eq!(t.observe(2, 0), 0);
        assert_eq!(t.observe(2, 1), 0);
        // A replay of an old sequence is not counted as negative drops.
        assert_eq!(t.observe(1, 3), 0);
        assert_eq!(t.drops(), 2);
        assert_eq!(t.publishers(), 2);
    }

    #[test]
    fn quantiles_interpolate_between_ranks() {
        let v = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(interpolated_quantile(&v, 0.0), 1.0);
        assert_eq!(interpolated_quantile(&v, 0.5), 3.0);
        assert_eq!(interpolated_quantile(&v, 1.0), 8.0);
        assert_eq!(interpolated_quantile(&[], 0.5), 0.0);
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut l = LatencySamples::default();
        for i in 1..=100 {
            l.record_us(i as f64);
        }
        let s = l.summary();
        assert_eq!(s.p50, 50.0);
        assert_eq!(s.p99, 99.0);
        assert_eq!(s.max, 100.0);
        assert_eq!(LatencySamples::default().summary().max, 0.0);
    }
}
