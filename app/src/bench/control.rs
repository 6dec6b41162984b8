//! `foresight bench control`: the bimanual leader→follower loop at 200 Hz
//! over virtual buses (native, or python-can's with `--interface
//! python-can:virtual`), with simulated Pipers answering like the real
//! ones: two pairs, each on its own thread, each leader and follower on its
//! own bus.
//!
//! The period is the leader's (it sends a set of joint frames every 5 ms);
//! jitter is how far the intervals between follower commands stray from it.
//! Latency runs from the moment the leader's last frame of a set arrived
//! (native: was sent; python-can: left python-can) to the moment the
//! follower's last command frame was accepted.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use foresight_drivers::calibration::Calibration;
use foresight_drivers::can::sim::{LeaderMotion, PiperRole, SimPiper};
use foresight_drivers::can::teleop::{PairLoop, PairStats};
use foresight_drivers::can::{CanSettings, DamiaoArm, DamiaoJoint, PiperArm, PiperLeader};
use foresight_drivers::SafetyGate;
use foresight_runtime::stats::{percentile, LatencySummary};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct ControlResult {
    interface: String,
    seconds: f64,
    pairs: usize,
    rate_hz: f64,
    period_jitter_us: LatencySummary,
    /// The same, measured where the leader's frames leave python-can.
    leader_jitter_us: LatencySummary,
    leader_to_command_us: LatencySummary,
    frames_per_s: f64,
    machine: MachineReference,
}

fn summary(mut v: Vec<f64>) -> LatencySummary {
    v.sort_by(f64::total_cmp);
    LatencySummary { p50: percentile(&v, 0.5), p99: percentile(&v, 0.99), max: v.last().copied().unwrap_or(0.0) }
}

/// What the machine itself does to a sleeping thread over a run: a thread
/// with no work on the loops' schedule, and the share of CPU time the
/// hypervisor gave to others (steal, from /proc/stat). Jitter that this
/// reference shows too is the machine's, not the loop's.
#[derive(Debug, Serialize)]
struct MachineReference {
    idle_thread_jitter_us: LatencySummary,
    steal_percent: Option<f64>,
}

/// (steal, total) jiffies over all CPUs; None off Linux.
fn cpu_jiffies() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let fields: Vec<u64> = stat.lines().next()?.split_whitespace().skip(1).filter_map(|f| f.parse().ok()).collect();
    // user nice system idle iowait irq softirq steal (guest time is inside user).
    Some((*fields.get(7)?, fields.iter().take(8).sum()))
}

/// Runs the reference thread until `stop`; call `finish` with what `start` returned.
fn reference_start(hz: f64, stop: Arc<AtomicBool>) -> (std::thread::JoinHandle<Vec<f64>>, Option<(u64, u64)>) {
    let thread = std::thread::spawn(move || {
        let mut ticker = foresight_runtime::clock::Ticker::new(hz);
        let (mut last, mut periods) = (None, Vec::new());
        while !stop.load(Ordering::Relaxed) {
            ticker.wait();
            let now = foresight_runtime::clock::now_ns();
            if let Some(prev) = last {
                periods.push((now - prev) as f64 / 1e3);
            }
            last = Some(now);
        }
        periods
    });
    (thread, cpu_jiffies())
}

fn reference_finish(
    (thread, before): (std::thread::JoinHandle<Vec<f64>>, Option<(u64, u64)>),
    hz: f64,
) -> MachineReference {
    let after = cpu_jiffies();
    let nominal = 1e6 / hz;
    let periods = thread.join().expect("reference thread");
    let jitter = periods.iter().skip(hz as usize).map(|p| (p - nominal).abs()).collect();
    let steal_percent = match (before, after) {
        (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => Some(100.0 * (s1 - s0) as f64 / (t1 - t0) as f64),
        _ => None,
    };
    MachineReference { idle_thread_jitter_us: summary(jitter), steal_percent }
}

fn print_reference(m: &MachineReference) {
    let r = &m.idle_thread_jitter_us;
    println!("  an idle thread, same schedule: p50 {:5.1} µs  p99 {:7.1} µs  max {:7.1} µs", r.p50, r.p99, r.max);
    if let Some(steal) = m.steal_percent {
        println!("  CPU time stolen by the hypervisor during the run: {steal:.1} %");
    }
}

pub fn run(json: bool, seconds: f64, interface: &str) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / SimPiper::RATE_HZ);
    let bus = |name: &str| CanSettings {
        interface: interface.into(),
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
    let reference_stop = Arc::new(AtomicBool::new(false));
    let reference = reference_start(SimPiper::RATE_HZ, reference_stop.clone());
    let before: u64 = counters.iter().map(|c| c.snapshot().frames_in + c.snapshot().frames_out).sum();
    let t0 = std::time::Instant::now();
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let after: u64 = counters.iter().map(|c| c.snapshot().frames_in + c.snapshot().frames_out).sum();
    let elapsed = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::SeqCst);
    reference_stop.store(true, Ordering::SeqCst);
    let machine = reference_finish(reference, SimPiper::RATE_HZ);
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
        interface: interface.into(),
        seconds: elapsed,
        pairs: stats.len(),
        rate_hz: commands as f64 / stats.len() as f64 / elapsed,
        period_jitter_us: summary(jitter),
        leader_jitter_us: summary(leader_jitter),
        leader_to_command_us: summary(latency),
        frames_per_s: (after - before) as f64 / elapsed,
        machine,
    };
    if json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        let (j, l) = (&result.period_jitter_us, &result.leader_to_command_us);
        println!("control loop, {} pairs over `{interface}` CAN buses, {:.1} s:", result.pairs, result.seconds);
        println!("  rate {:.1} Hz per pair, {:.0} CAN frames/s in all", result.rate_hz, result.frames_per_s);
        println!("  period jitter       p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", j.p50, j.p99, j.max);
        let lj = &result.leader_jitter_us;
        println!("  (of which leader)   p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", lj.p50, lj.p99, lj.max);
        println!("  leader → command    p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", l.p50, l.p99, l.max);
        print_reference(&result.machine);
    }
    Ok(())
}

/// Two OpenArm-style arms of Damiao motors (8 each: 2 DM8009, 2 DM4340,
/// 4 DM4310, as `can-virtual-damiao.toml`), each on its own bus and loop
/// thread at `hz`: read, gate, one MIT frame per motor, every tick.
#[derive(Debug, Serialize)]
struct DamiaoResult {
    interface: String,
    seconds: f64,
    arms: usize,
    motors_per_arm: usize,
    target_hz: f64,
    rate_hz: f64,
    period_jitter_us: LatencySummary,
    /// Command sent → the last of the arm's motors answered.
    round_trip_us: LatencySummary,
    /// Ticks a period or more after a command where some motor had not answered it.
    late_replies: u64,
    frames_per_s: f64,
    machine: MachineReference,
}

struct DamiaoStats {
    periods_us: Vec<f64>,
    round_trips_us: Vec<f64>,
    late: u64,
    ticks: u64,
}

fn damiao_loop(mut arm: DamiaoArm, hz: f64, stop: &AtomicBool) -> DamiaoStats {
    use foresight_drivers::Arm;
    use foresight_runtime::clock::{now_ns, Ticker};
    use foresight_runtime::msg::ArmCommand;

    let mut ticker = Ticker::new(hz);
    let mut gate = SafetyGate::new(arm.limits().clone(), 0.05, 3 * ticker.period_ns());
    let mut stats = DamiaoStats { periods_us: Vec::new(), round_trips_us: Vec::new(), late: 0, ticks: 0 };
    let (mut last_sent, start) = (None::<u64>, now_ns());
    while !stop.load(Ordering::Relaxed) {
        ticker.wait();
        let now = now_ns();
        let measured = arm.read(now);
        if let Some(sent) = last_sent {
            let replies = arm.reply_times_ns();
            if replies.iter().all(|t| *t >= sent) {
                let last = replies.iter().copied().max().unwrap_or(sent);
                stats.round_trips_us.push((last - sent) as f64 / 1e3);
            } else if now - sent >= ticker.period_ns() {
                // (A tick that comes early, catching up, is not a late reply.)
                stats.late += 1;
            }
        }
        // A slow wave on every joint, inside the limits.
        let t = (now - start) as f64 / 1e9;
        let target: Vec<f32> = (0..measured.position.len())
            .map(|j| (0.4 * (std::f64::consts::TAU * (t / 4.0 + j as f64 / 8.0)).sin()) as f32)
            .collect();
        gate.on_command(&ArmCommand::position_target(&target), now);
        gate.set_fault(arm.fault().is_some());
        let out = gate.step(now, &measured.position);
        arm.command(&out.target);
        let sent = now_ns();
        if let Some(prev) = last_sent {
            stats.periods_us.push((sent - prev) as f64 / 1e3);
        }
        last_sent = Some(sent);
        stats.ticks += 1;
    }
    stats
}

pub fn run_damiao(json: bool, seconds: f64, interface: &str, hz: f64) -> Result<()> {
    use foresight_drivers::can::damiao::MotorModel;
    use foresight_drivers::can::sim::{SimDamiao, SimMotor};
    use foresight_drivers::JointLimits;

    let models = [
        MotorModel::DM8009,
        MotorModel::DM8009,
        MotorModel::DM4340,
        MotorModel::DM4340,
        MotorModel::DM4310,
        MotorModel::DM4310,
        MotorModel::DM4310,
        MotorModel::DM4310,
    ];
    let stop = Arc::new(AtomicBool::new(false));
    let (mut devices, mut workers, mut counters) = (Vec::new(), Vec::new(), Vec::new());
    for side in ["left", "right"] {
        let settings = CanSettings {
            interface: interface.into(),
            channel: format!("bench-damiao-{side}-{}", std::process::id()),
            bitrate: None,
        };
        let motors = SimMotor::chain(&models);
        devices.push(SimDamiao::spawn(&settings, motors.clone())?);
        let joints = motors
            .iter()
            .map(|m| DamiaoJoint { slave_id: m.slave_id, master_id: m.master_id, model: m.model, kp: 30.0, kd: 1.0 })
            .collect();
        let limits = JointLimits::new(vec![-1.5; models.len()], vec![1.5; models.len()])?;
        let arm = DamiaoArm::connect(&settings, joints, Calibration::identity(side, &limits))?;
        counters.push(arm.bus().counters().clone());
        let s = stop.clone();
        workers
            .push(std::thread::Builder::new().name(format!("damiao-{side}")).spawn(move || damiao_loop(arm, hz, &s))?);
    }
    let frames = || counters.iter().map(|c| c.snapshot().frames_in + c.snapshot().frames_out).sum::<u64>();
    // The first second: the motors settle and the schedule starts.
    std::thread::sleep(Duration::from_secs(1));
    let reference_stop = Arc::new(AtomicBool::new(false));
    let reference = reference_start(hz, reference_stop.clone());
    let before = frames();
    let t0 = std::time::Instant::now();
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let elapsed = t0.elapsed().as_secs_f64();
    let after = frames();
    stop.store(true, Ordering::SeqCst);
    reference_stop.store(true, Ordering::SeqCst);
    let machine = reference_finish(reference, hz);
    let stats: Vec<DamiaoStats> = workers.into_iter().map(|w| w.join().expect("arm thread")).collect();
    drop(devices);

    let skip = hz as usize;
    let nominal = 1e6 / hz;
    let jitter = stats.iter().flat_map(|s| s.periods_us.iter().skip(skip).map(|p| (p - nominal).abs())).collect();
    let round_trips = stats.iter().flat_map(|s| s.round_trips_us.iter().skip(skip).copied()).collect();
    let ticks: u64 = stats.iter().map(|s| s.ticks).sum();
    let result = DamiaoResult {
        interface: interface.into(),
        seconds: elapsed,
        arms: stats.len(),
        motors_per_arm: models.len(),
        target_hz: hz,
        rate_hz: ticks as f64 / stats.len() as f64 / (elapsed + 1.0),
        period_jitter_us: summary(jitter),
        round_trip_us: summary(round_trips),
        late_replies: stats.iter().map(|s| s.late).sum(),
        frames_per_s: (after - before) as f64 / elapsed,
        machine,
    };
    if json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        let (j, r) = (&result.period_jitter_us, &result.round_trip_us);
        println!(
            "Damiao loop, {} arms × {} motors over `{interface}` CAN buses at {hz} Hz, {:.1} s:",
            result.arms, result.motors_per_arm, result.seconds
        );
        println!("  rate {:.1} Hz per arm, {:.0} CAN frames/s in all", result.rate_hz, result.frames_per_s);
        println!("  period jitter       p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", j.p50, j.p99, j.max);
        println!("  command → replies   p50 {:7.1} µs  p99 {:7.1} µs  max {:7.1} µs", r.p50, r.p99, r.max);
        println!("  ticks a period after a command with a reply missing: {} of {ticks}", result.late_replies);
        print_reference(&result.machine);
    }
    Ok(())
}
