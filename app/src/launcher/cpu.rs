//! The CPU a node used, across its restarts: each live process's user and
//! system time is read from `/proc/PID/stat` about once a second and when
//! the run stops; a process that died keeps its last reading.

use std::time::{Duration, Instant};

const EVERY: Duration = Duration::from_secs(1);

#[derive(Debug)]
pub struct CpuMeter {
    /// Seconds used by the node's earlier processes.
    ended_s: f64,
    /// The current process's last reading.
    live_s: f64,
    last_read: Option<Instant>,
    since: Instant,
}

impl Default for CpuMeter {
    fn default() -> Self {
        Self { ended_s: 0.0, live_s: 0.0, last_read: None, since: Instant::now() }
    }
}

impl CpuMeter {
    /// Reads `pid` when a second has passed since the last reading (or when `now_anyway`).
    pub fn sample(&mut self, pid: u32, now_anyway: bool) {
        if !now_anyway && self.last_read.is_some_and(|t| t.elapsed() < EVERY) {
            return;
        }
        self.last_read = Some(Instant::now());
        if let Some(s) = process_cpu_s(pid) {
            self.live_s = s;
        }
    }

    /// The current process ended: its last reading counts from now on.
    pub fn process_ended(&mut self) {
        self.ended_s += self.live_s;
        self.live_s = 0.0;
    }

    pub fn seconds(&self) -> f64 {
        self.ended_s + self.live_s
    }

    /// CPU seconds per second since the node was first started (1.0: one core busy).
    pub fn cores(&self) -> f64 {
        self.seconds() / self.since.elapsed().as_secs_f64().max(1e-9)
    }
}

/// User + system seconds of a process, all its threads.
pub fn process_cpu_s(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    parse_stat(&stat)
}

/// Fields 14 and 15 of `/proc/PID/stat` (utime, stime), in seconds. The
/// command name (field 2) may hold spaces and parentheses: count after the last `)`.
fn parse_stat(stat: &str) -> Option<f64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let (utime, stime): (u64, u64) = (fields.get(11)?.parse().ok()?, fields.get(12)?.parse().ok()?);
    // SAFETY: sysconf has no preconditions.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    Some((utime + stime) as f64 / ticks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_command_name_with_spaces_and_parentheses_is_skipped() {
        let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let stat = "4242 (camera (top) 1) S 1 4242 4242 0 -1 4194560 500 0 0 0 150 50 0 0 20 0 3 0 100 1 2 3";
        assert_eq!(parse_stat(stat), Some(200.0 / ticks));
        assert_eq!(parse_stat("garbage"), None);
    }

    #[test]
    fn this_process_has_used_some_cpu_and_a_dead_process_keeps_its_count() {
        let spin = Instant::now();
        while spin.elapsed() < Duration::from_millis(50) {
            std::hint::black_box(spin.elapsed());
        }
        let mut m = CpuMeter::default();
        m.sample(std::process::id(), true);
        let first = m.seconds();
        assert!(first > 0.0, "{first}");
        m.process_ended();
        m.sample(u32::MAX, true); // no such process: nothing read
        assert_eq!(m.seconds(), first);
    }
}
