//! A leader→follower pair in one process, event-driven: a follower command
//! goes out as soon as the leader's last joint frame of a set arrives, and
//! at least once per period so the safety gate's watchdog runs when the
//! leader goes quiet. `foresight bench control` measures this loop; the
//! timing tests hold it to the watchdog and e-stop budgets.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{ArmCommand, Mode};
use foresight_runtime::setup::GripperMap;

use super::PiperLeader;
use crate::arm::Arm;
use crate::safety::{HoldReason, SafetyGate};

/// What one pair's loop saw.
#[derive(Debug, Clone, Default)]
pub struct PairStats {
    /// Follower commands sent after a fresh leader reading.
    pub commands: u64,
    /// Intervals between those commands, µs.
    pub periods_us: Vec<f64>,
    /// Leader set received → follower command sent, µs.
    pub latency_us: Vec<f64>,
    /// Intervals between leader sets as they left python-can, µs: the part
    /// of the jitter that comes before this loop.
    pub leader_periods_us: Vec<f64>,
    /// When the gate began (or stopped) holding, and why.
    pub holds: Vec<(u64, Option<HoldReason>)>,
    /// When the last leader reading arrived.
    pub last_leader_ns: u64,
}

pub struct PairLoop {
    pub leader: PiperLeader,
    pub follower: Box<dyn Arm + Send>,
    pub gate: SafetyGate,
    pub gripper: Option<GripperMap>,
    pub period: Duration,
}

impl PairLoop {
    /// Runs until `stop`; `estop` latches an e-stop at the next iteration.
    pub fn run(&mut self, stop: &AtomicBool, estop: &AtomicBool) -> PairStats {
        let mut stats = PairStats::default();
        let (mut last_sent, mut last_hold) = (None::<u64>, None);
        let mut estopped = false;
        while !stop.load(Ordering::Relaxed) {
            let reading = match self.leader.next(self.period) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!("leader: {e}");
                    None
                }
            };
            let now = now_ns();
            if let Some(r) = &reading {
                let mut q = r.position.clone();
                if let Some(map) = self.gripper {
                    map.apply(&mut q);
                }
                self.gate.on_command(&ArmCommand::position_target(&q), now);
                if stats.last_leader_ns > 0 {
                    stats.leader_periods_us.push((r.received_ns - stats.last_leader_ns) as f64 / 1e3);
                }
                stats.last_leader_ns = r.received_ns;
            }
            if estop.load(Ordering::Relaxed) && !estopped {
                self.gate.on_mode(Mode::EStop);
                estopped = true;
            }
            let measured = self.follower.read(now);
            self.gate.set_fault(self.follower.fault().is_some());
            let out = self.gate.step(now, &measured.position);
            self.follower.command(&out.target);
            let sent = now_ns();
            if out.hold != last_hold {
                stats.holds.push((sent, out.hold));
                last_hold = out.hold;
            }
            if let Some(r) = reading {
                stats.commands += 1;
                stats.latency_us.push(sent.saturating_sub(r.received_ns) as f64 / 1e3);
                if let Some(prev) = last_sent {
                    stats.periods_us.push((sent - prev) as f64 / 1e3);
                }
                last_sent = Some(sent);
            }
        }
        stats
    }
}
