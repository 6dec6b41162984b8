//! Against a lockstep sim, an observation must be the step's own. The sim
//! stamps a step's arm states, frame and status alike; locally they arrive
//! in that order, but over a bridge the status can overtake the frame (they
//! travel on separate Zenoh channels), and a chunk asked for then would see
//! the last step's frame: the same seed would drive another trajectory.
//! So a chunk waits until every input carries at least the status's stamp.
//! A frame lost on the way cannot stall the sim: after [`GRACE`] the policy
//! goes on with what it has, and says so.

use std::time::{Duration, Instant};

/// How long an ask waits for the step's frames and states.
pub const GRACE: Duration = Duration::from_millis(250);

/// Inputs stamped this little before the status are still its step's: the
/// bridge may move its clock-offset estimate between relaying the frame and
/// the status (by tens of microseconds on a LAN), while the last step's
/// frame is older by a whole round trip over the bridge, a physics step
/// and a render.
const SLACK_NS: u64 = 250_000;

pub struct StepSync {
    /// Only a lockstep sim that renders every step stamps each step's frame.
    on: bool,
    status_ns: u64,
    waiting_since: Option<Instant>,
    /// Steps whose inputs had not come after [`GRACE`], and whether this one is counted.
    pub late: u64,
    counted: bool,
}

impl StepSync {
    pub fn new(on: bool) -> Self {
        Self { on, status_ns: 0, waiting_since: None, late: 0, counted: false }
    }

    /// A sim status arrived, stamped `stamp_ns`.
    pub fn status(&mut self, stamp_ns: u64) {
        if stamp_ns != self.status_ns {
            (self.status_ns, self.waiting_since, self.counted) = (stamp_ns, None, false);
        }
    }

    /// Whether inputs stamped `stamps` may be asked on now.
    pub fn ready(&mut self, stamps: impl IntoIterator<Item = u64>, now: Instant) -> bool {
        if !self.on || stamps.into_iter().all(|t| t + SLACK_NS >= self.status_ns) {
            return true;
        }
        let since = *self.waiting_since.get_or_insert(now);
        if now.duration_since(since) < GRACE {
            return false;
        }
        if !self.counted {
            self.counted = true;
            self.late += 1;
            if self.late == 1 {
                tracing::warn!(
                    "a sim step's frame or states did not come within {} ms: asking on the last ones",
                    GRACE.as_millis()
                );
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ask_waits_for_inputs_of_the_status_step_and_then_at_most_the_grace() {
        const MS: u64 = 1_000_000;
        let mut s = StepSync::new(true);
        let t0 = Instant::now();
        s.status(10 * MS);
        assert!(s.ready([10 * MS, 10 * MS], t0), "frame and states of the step");
        assert!(s.ready([10 * MS - 20_000, 10 * MS], t0), "an offset update's microseconds");
        s.status(20 * MS);
        assert!(!s.ready([10 * MS, 20 * MS], t0), "the frame is the last step's");
        assert!(!s.ready([10 * MS, 20 * MS], t0 + GRACE / 2));
        assert!(s.ready([20 * MS, 20 * MS], t0 + GRACE / 2), "it came");
        assert_eq!(s.late, 0);
        s.status(30 * MS);
        assert!(!s.ready([20 * MS, 30 * MS], t0 + GRACE));
        assert!(s.ready([20 * MS, 30 * MS], t0 + GRACE * 2), "lost: go on");
        assert!(s.ready([20 * MS, 30 * MS], t0 + GRACE * 3));
        assert_eq!(s.late, 1, "one step late, counted once");
        // Off (wall clock, or a sim that renders every few steps): never waits.
        let mut off = StepSync::new(false);
        off.status(5_000);
        assert!(off.ready([1], t0));
    }
}
