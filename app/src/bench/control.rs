//! `foresight bench control`: the bimanual leader→follower loop at 200 Hz
//! over python-can virtual buses, with simulated Pipers answering like the
//! real ones: two pairs, each on its own thread, each leader and follower on
//! its own bus.
//!
//! The period is the leader's (it sends a set of joint frames every 5 ms);
//! jitter is how far the intervals between follower commands stray from it.
//! Latency runs from the moment the leader's last frame of a set left
//! python-can to the moment the follower's last command frame was accepted.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use foresight_drivers::calibration::Calibration;
use foresight_drivers::can::sim::{LeaderMotion, PiperRole, SimPiper};
use foresight_drivers::can::teleop::{PairLoop, PairStats};
use foresight_drivers::can::{CanSettings, PiperArm, PiperLeader};
use foresight_drivers::SafetyGate;
use foresight_runtime::stats::{percentile, LatencySummary};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct ControlResult {
    seconds: f64,
    pairs: usize,
    rate_hz: f64,
    period_jitter_us: LatencySummary,
    /// The same, measured where the leader's frames leave python-can.
    leader_jitter_us: LatencySummary,
    leader_to_command_us: LatencySummary,
    frames_per_s: f64,
}

fn summary(mut v: Vec<f64>) -> LatencySummary {
    v.sort_by(f64::total_cmp);
    LatencySummary { p50: percentile(&v, 0.5), p99: percentile(&v, 0.99), max: v.last().copied().unwrap_or(0.0) }
}

pub fn run(json: bool, seconds: f64) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / SimPiper::RATE_HZ);
    let bus = |name: &str| CanSettings {
        interface: "virtual".into(),
        channel: format!("bench-{name}-{}", std::process::id()),
        bitrate: None,
    };
    let (stop, estop) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
    let mut devices = Vec::new();
    let mut workers = Vec::new();
    let mut counters = Vec::new();
    for side in ["left", "right"] {
        let (leader_bus, follower_bus) = (bus(&format!("leader-{side}")), bus(&format!("follower-{side}")));
        let motion = LeaderMotion { period_s: 4.0, amplitude: 0.3 };
        let limits = PiperArm::vendor_limits();
        let start = limits.middle();
        devices.push(SimPiper::spawn(&leader_bus, PiperRole::Leader(motion), [0.0; 7])?);
        devices.push(SimPiper::spawn(&follower_bus, PiperRole::Follower, start.clone().try_into().expect("7"))?);
        let leader = PiperLeader::connect(&leader_bus, Calibration::identity(side, &limits))?;
        let mut follower = PiperArm::connect(&follower_bus, Calibration::identity(side, &limits))?;
        follower.wait_for_feedback(Duration::from_secs(2))?;
        counters.push(leader.bus().counters().clone());
        counters.push(follower.bus().counters().clone());
        let gate = SafetyGate::new(limits, 0.05, 3 * period.as_nanos() as u64);
        let mut pair = PairLoop { leader, follower: Box::new(follower), gate, gripper: None, period };
        let (s, e) = (stop.clone(), estop.clone());
        workers.push(std::thread::Builder::new().name(format!("pair-{side}")).spawn(move || pair.run(&s, &e))?);
    }
    let before: u64 = counters.iter().map(|c| c.snapshot().frames_in + c.snapshot().frames_out).sum();
    let t0 = std::time::Instant::now();
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let after: u64 = counters.iter().map(|c| c.snapshot().frames_in + c.snapshot().frames_out).sum();
    let elapsed = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::SeqCst);
    let stats: Vec<PairStats> = workers.into_iter().map(|w| w.join().expect("pair thread")).collect();
    drop(devices);

    // The first second is start-up (the follower walking to the leader).
    let skip = SimPiper::RATE_HZ as usize;
    let nominal = period.as_secs_f64() * 1e6;
    let jitter: Vec<f64> =
        stats.iter().flat_map(|s| s.periods_us.iter().skip(skip).map(|p| (p - nominal).abs())).collect();
    let leader_jitter: Vec<f64> =
        stats.iter().flat_map(|s| s.leader_periods_us.iter().skip(skip).map(|p| (p - nominal).abs())).collect();
    let latency: Vec<f64> = stats.iter().flat_map(|s| s.latency_us.iter().skip(skip).copied()).collect();
    let commands: u64 = stats.iter().map(|s| s.commands).sum();
    let result = ControlResult {
        seconds: elapsed,
        pairs: stats.len(),
        rate_hz: commands as f64 / stats.len() as f64 / elapsed,
        period_jitter_us: summary(jitter),
        leader_jitter_us: summary(leader_jitter),
        leader_to_command_us: summary(latency),
        frames_per_s: (after - before) as f64 / elapsed,
    };
    if json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        let (j, l) = (&result.period_jitter_us, &result.leader_to_command_us);
        println!("control loop, {} pairs over virtual CAN, {:.1} s:", result.pairs, result.seconds);
        println!("  rate {:.1} Hz per pair, {:.0} CAN frames/s in all", result.rate_hz, result.frames_per_s);
        println!("  period jitter       p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", j.p50, j.p99, j.max);
        let lj = &result.leader_jitter_us;
        println!("  (of which leader)   p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", lj.p50, lj.p99, lj.max);
        println!("  leader → command    p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", l.p50, l.p99, l.max);
    }
    Ok(())
}
