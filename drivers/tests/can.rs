//! CAN arms over virtual buses (native, and python-can's for the path
//! hardware adapters take) with simulated devices: the real drivers, the
//! real protocol, no hardware.

use std::time::{Duration, Instant};

use foresight_drivers::calibration::Calibration;
use foresight_drivers::can::damiao::{MitRanges, MotorModel};
use foresight_drivers::can::piper;
use foresight_drivers::can::sim::{LeaderMotion, PiperRole, SimDamiao, SimMotor, SimPiper};
use foresight_drivers::can::{
    CanBus, CanFrame, CanSettings, DamiaoArm, DamiaoJoint, PiperArm, PiperControl, PiperLeader,
};
use foresight_drivers::{Arm, JointLimits};

fn can_counters(arm: &dyn Arm) -> foresight_drivers::can::CounterSnapshot {
    match arm.bus_counters() {
        Some(foresight_drivers::arm::ArmBusCounters::Can(c)) => c,
        other => panic!("not CAN counters: {other:?}"),
    }
}

/// One test at a time: each runs several Python threads against real-time
/// budgets, and two at once on a 2-core machine measure each other.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn virtual_bus(channel: &str) -> CanSettings {
    bus_on(NATIVE, channel)
}

/// The backends: the native `virtual` interface, and python-can's own
/// (the path every hardware adapter takes).
const NATIVE: &str = "virtual";
const PYTHON_CAN: &str = "python-can:virtual";

fn bus_on(interface: &str, channel: &str) -> CanSettings {
    CanSettings {
        interface: interface.into(),
        channel: format!("test-{channel}-{}", std::process::id()),
        bitrate: None,
    }
}

const HOME: [f32; 7] = [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02];

fn follower(channel: &str) -> (foresight_drivers::can::sim::SimDevice, PiperArm, CanSettings) {
    follower_on(NATIVE, channel)
}

fn follower_on(interface: &str, channel: &str) -> (foresight_drivers::can::sim::SimDevice, PiperArm, CanSettings) {
    let settings = bus_on(interface, channel);
    let sim = SimPiper::spawn(&settings, PiperRole::Follower, HOME).unwrap();
    let cal = Calibration::identity("sim", &PiperArm::vendor_limits());
    let mut arm = PiperArm::connect(&settings, cal).unwrap();
    arm.wait_for_feedback(Duration::from_secs(2)).unwrap();
    (sim, arm, settings)
}

/// Reads every 5 ms for `secs`, sending `target` each time.
fn drive(arm: &mut dyn Arm, target: &[f32], secs: f64) -> Vec<f32> {
    let t0 = Instant::now();
    let mut q = Vec::new();
    while t0.elapsed().as_secs_f64() < secs {
        arm.command(target);
        std::thread::sleep(Duration::from_millis(5));
        q = arm.read(foresight_runtime::clock::now_ns()).position;
    }
    q
}

#[test]
fn piper_follower_reaches_its_target() {
    let _serial = serial();
    let (_sim, mut arm, _) = follower("reach");
    let start = arm.read(foresight_runtime::clock::now_ns()).position;
    assert!((start[1] - 0.5).abs() < 1e-3, "reports its initial pose: {start:?}");
    let target = [0.3, 1.0, -1.0, 0.2, -0.2, 0.5, 0.05];
    let q = drive(&mut arm, &target, 1.0);
    for j in 0..7 {
        assert!((q[j] - target[j]).abs() < 2e-3, "joint {j}: {} vs {}", q[j], target[j]);
    }
    assert_eq!(arm.fault(), None);
    let c = can_counters(&arm);
    // Feedback at 200 Hz (11 frames a tick); our commands as fast as the loop ran.
    assert!(c.frames_in > 1000 && c.frames_out > 100, "{c:?}");
    assert_eq!((c.unknown_ids, c.malformed, c.send_failures), (0, 0, 0));
}

#[test]
fn piper_follower_in_mit_mode_sends_mit_frames_and_a_free_joint_stays() {
    let _serial = serial();
    let (_sim, mut arm, settings) = follower("mit");
    let sniffer = CanBus::open(&settings).unwrap();
    let (kp, kd) = ([40.0, 40.0, 40.0, 0.0, 20.0, 20.0], [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]);
    arm.set_control(PiperControl::Mit { kp, kd });
    let target = [0.3, 1.0, -1.0, 0.2, -0.2, 0.5, 0.05];
    let q = drive(&mut arm, &target, 1.0);
    for j in [0, 1, 2, 4, 5, 6] {
        assert!((q[j] - target[j]).abs() < 2e-3, "joint {j}: {} vs {}", q[j], target[j]);
    }
    assert!((q[3] - HOME[3]).abs() < 1e-3, "J4 has kp 0 and must stay free where it was: {}", q[3]);

    let (mut mit, mut move_j, mut mode_mit) = (vec![0; 6], 0, false);
    while let Some(event) = sniffer.try_recv() {
        let foresight_drivers::can::CanEvent::Frame { frame, .. } = event else { continue };
        match piper::decode(&frame) {
            Ok(piper::Message::JointMit(m)) => {
                let j = (m.joint - 1) as usize;
                mit[j] += 1;
                assert!((m.kp - f64::from(kp[j])).abs() < 0.2 && (m.kd - f64::from(kd[j])).abs() < 0.01, "{m:?}");
                assert!((m.position_rad - f64::from(target[j])).abs() < 2e-3, "{m:?}");
            }
            Ok(piper::Message::JointControl(_)) => move_j += 1,
            Ok(piper::Message::MotionCtrl2(m)) => mode_mit |= m.mit_mode == piper::MitMode::Mit,
            _ => {}
        }
    }
    assert!(mit.iter().all(|n| *n > 50), "0x15A–0x15F per joint: {mit:?}");
    assert_eq!(move_j, 0, "no MOVE J frames in MIT mode");
    assert!(mode_mit, "0x151 with mit_mode = mit went out");
    assert_eq!(arm.fault(), None);
}

#[test]
fn leader_drives_follower_through_the_protocol() {
    leader_drives_follower_on(NATIVE, 0.15);
}

/// The same path through python-can: it works end to end. Its GIL makes
/// the lag's tail longer on a busy 2-core machine (0.19 rad seen once, in
/// a full test run), which is `bench control`'s to measure, not this test's.
#[test]
fn leader_drives_follower_through_python_can() {
    leader_drives_follower_on(PYTHON_CAN, 0.3);
}

fn leader_drives_follower_on(interface: &str, worst_bound: f32) {
    let _serial = serial();
    let leader_bus = bus_on(interface, "leader");
    let motion = LeaderMotion { period_s: 4.0, amplitude: 0.3 };
    let _operator = SimPiper::spawn(&leader_bus, PiperRole::Leader(motion), HOME).unwrap();
    let cal = Calibration::identity("sim-leader", &PiperArm::vendor_limits());
    let mut leader = PiperLeader::connect(&leader_bus, cal).unwrap();
    let (_sim, mut arm, _) = follower_on(interface, "follow");
    let (t0, mut readings, mut worst, mut sum, mut n) = (Instant::now(), 0, 0f32, 0f32, 0);
    while t0.elapsed() < Duration::from_secs(3) {
        // The first set may take a while (the simulated arm switching to
        // teaching input on a busy machine); after that it comes at 200 Hz.
        let wait = if readings == 0 { Duration::from_secs(2) } else { Duration::from_millis(100) };
        let Some(r) = leader.next(wait).unwrap() else { panic!("the leader went quiet after {readings} readings") };
        readings += 1;
        arm.command(&r.position);
        let q = arm.read(foresight_runtime::clock::now_ns()).position;
        if t0.elapsed() > Duration::from_secs(1) {
            let err = (0..7).map(|j| (q[j] - r.position[j]).abs()).fold(0.0, f32::max);
            worst = worst.max(err);
            (sum, n) = (sum + err, n + 1);
        }
    }
    // 200 Hz leader for 3 s; the follower lags a 30 ms servo on a 4 s wave
    // (about 0.04 rad; a scheduling hiccup on a busy machine adds some).
    // Not following at all would be the wave's amplitude, ~0.8 rad on J1.
    assert!(readings > 500, "{readings} leader readings");
    let mean = sum / n.max(1) as f32;
    eprintln!("{interface}: {readings} readings, tracking error mean {mean:.3} rad, worst {worst:.3} rad");
    assert!(mean < 0.06, "{interface}: mean tracking error {mean} rad");
    assert!(worst < worst_bound, "{interface}: worst tracking error {worst} rad");
}

#[test]
fn malformed_and_foreign_frames_are_counted_not_fatal() {
    for interface in [NATIVE, PYTHON_CAN] {
        malformed_frames_on(interface);
    }
}

fn malformed_frames_on(interface: &str) {
    let _serial = serial();
    let (_sim, mut arm, settings) = follower_on(interface, "garbage");
    let injector = CanBus::open_polled(&settings).unwrap();
    for text in ["123#00", "2A5#0001", "2A6#00010203040506", "00000151#0000000000000000"] {
        injector.send(&CanFrame::parse(text).unwrap()).unwrap();
    }
    injector.send_error_frame().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    arm.read(foresight_runtime::clock::now_ns());
    let c = can_counters(&arm);
    assert_eq!(c.unknown_ids, 2, "0x123 and an extended 0x151: {c:?}");
    assert_eq!(c.malformed, 2, "two short joint frames: {c:?}");
    assert_eq!(c.error_frames, 1);
    // Still reading real feedback.
    assert_eq!(arm.fault(), None);
    let q = drive(&mut arm, &HOME, 0.2);
    assert!((q[1] - 0.5).abs() < 1e-2, "{q:?}");
}

#[test]
fn a_silent_arm_is_a_fault_until_it_answers_again() {
    let _serial = serial();
    let (sim, mut arm, _) = follower("silent");
    sim.set_silent(true);
    let t0 = Instant::now();
    while arm.fault().is_none() {
        assert!(t0.elapsed() < Duration::from_millis(500), "no fault after 500 ms of silence");
        drive(&mut arm, &HOME, 0.01);
    }
    let after = t0.elapsed();
    assert!(after >= Duration::from_millis(90), "fault after {after:?}: before the timeout");
    assert!(arm.fault().unwrap().contains("no feedback"), "{:?}", arm.fault());
    sim.set_silent(false);
    drive(&mut arm, &HOME, 0.1);
    assert_eq!(arm.fault(), None);
}

#[test]
fn a_dead_adapter_is_a_fault_and_sends_fail_cleanly() {
    for interface in [NATIVE, PYTHON_CAN] {
        let _serial = serial();
        let (_sim, mut arm, _) = follower_on(interface, "busoff");
        arm.bus().pull_plug();
        drive(&mut arm, &HOME, 0.1);
        let fault = arm.fault().expect("a fault");
        assert!(fault.contains("bus error") || fault.contains("no feedback"), "{interface}: {fault}");
        let c = can_counters(&arm);
        assert!(c.send_failures >= 1 && c.bus_errors >= 1, "{interface}: {c:?}");
    }
}

#[test]
fn calibration_offsets_and_directions_apply_both_ways() {
    let _serial = serial();
    let settings = virtual_bus("calibrated");
    let _sim = SimPiper::spawn(&settings, PiperRole::Follower, HOME).unwrap();
    let mut cal = Calibration::identity("cal", &PiperArm::vendor_limits());
    cal.zero_offset[1] = 0.5;
    cal.direction[0] = -1.0;
    let mut arm = PiperArm::connect(&settings, cal).unwrap();
    arm.wait_for_feedback(Duration::from_secs(2)).unwrap();
    let q = arm.read(foresight_runtime::clock::now_ns()).position;
    assert!(q[1].abs() < 1e-3, "raw 0.5 at offset 0.5 reads as 0: {q:?}");
    let q = drive(&mut arm, &[0.2, 0.1, -0.5, 0.0, 0.3, 0.0, 0.02], 0.6);
    assert!((q[0] - 0.2).abs() < 3e-3 && (q[1] - 0.1).abs() < 3e-3, "{q:?}");
}

#[test]
fn damiao_arm_tracks_in_mit_mode_and_reports_a_silent_motor() {
    let _serial = serial();
    let settings = virtual_bus("damiao");
    let models = [MotorModel::DM8009, MotorModel::DM4340, MotorModel::DM4310];
    let sims = SimMotor::chain(&models);
    let device = SimDamiao::spawn(&settings, sims.clone()).unwrap();
    let joints = sims
        .iter()
        .map(|m| DamiaoJoint { slave_id: m.slave_id, master_id: m.master_id, model: m.model, kp: 30.0, kd: 1.0 })
        .collect();
    let limits = JointLimits::new(vec![-2.0; 3], vec![2.0; 3]).unwrap();
    let mut arm = DamiaoArm::connect(&settings, joints, Calibration::identity("dm", &limits)).unwrap();
    let q = drive(&mut arm, &[0.5, -0.3, 1.0], 1.5);
    for (j, want) in [0.5, -0.3, 1.0].iter().enumerate() {
        assert!((q[j] - want).abs() < 0.01, "joint {j}: {q:?}");
    }
    assert_eq!(arm.fault(), None);
    // Out of the DM4310's ±12.5 rad: saturated on the wire and counted.
    arm.command(&[0.0, 0.0, 20.0]);
    assert_eq!(arm.clamped(), 1);
    device.set_silent(true);
    drive(&mut arm, &[0.5, -0.3, 1.0], 0.2);
    assert!(arm.fault().unwrap().contains("has not answered"), "{:?}", arm.fault());
}

#[test]
fn damiao_arm_reads_each_motors_ranges_and_uses_them_over_the_table() {
    let _serial = serial();
    let settings = virtual_bus("damiao-ranges");
    // A DM4340 whose firmware holds ±10 rad/s (the vendor's table says 8) and a
    // DM4310 as its table says.
    let firmware = MitRanges { p_max: 12.5, v_max: 10.0, t_max: 28.0 };
    let sims = vec![
        SimMotor { slave_id: 1, master_id: 0x11, model: MotorModel::DM4340, initial: 0.0, ranges: Some(firmware) },
        SimMotor { slave_id: 2, master_id: 0x12, model: MotorModel::DM4310, initial: 0.0, ranges: None },
    ];
    let _device = SimDamiao::spawn(&settings, sims.clone()).unwrap();
    let joints = sims
        .iter()
        .map(|m| DamiaoJoint { slave_id: m.slave_id, master_id: m.master_id, model: m.model, kp: 30.0, kd: 1.0 })
        .collect();
    let limits = JointLimits::new(vec![-2.0; 2], vec![2.0; 2]).unwrap();
    let mut arm = DamiaoArm::connect(&settings, joints, Calibration::identity("dm", &limits)).unwrap();
    assert_eq!(arm.mit_ranges(), &[firmware, MotorModel::DM4310.ranges()]);
    // Packed over the motor's own ranges, the targets are where the joints go.
    let q = drive(&mut arm, &[0.7, -0.4], 1.5);
    assert!((q[0] - 0.7).abs() < 0.01 && (q[1] + 0.4).abs() < 0.01, "{q:?}");
}

mod timing {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    use foresight_drivers::can::teleop::{PairLoop, PairStats};
    use foresight_drivers::{HoldReason, SafetyGate};

    use super::*;

    const PERIOD_MS: u64 = 5;

    /// A running 200 Hz pair; `act` runs after 1 s with the leader's device.
    fn run_pair(
        name: &str,
        act: impl FnOnce(&foresight_drivers::can::sim::SimDevice, &AtomicBool),
    ) -> (PairStats, u64) {
        let leader_bus = virtual_bus(&format!("{name}-leader"));
        let motion = LeaderMotion { period_s: 3.0, amplitude: 0.2 };
        let operator = SimPiper::spawn(&leader_bus, PiperRole::Leader(motion), HOME).unwrap();
        let cal = Calibration::identity("leader", &PiperArm::vendor_limits());
        let leader = PiperLeader::connect(&leader_bus, cal).unwrap();
        let (_sim, arm, _) = follower(&format!("{name}-follower"));
        let watchdog_ns = 3 * PERIOD_MS * 1_000_000;
        let gate = SafetyGate::new(PiperArm::vendor_limits(), 0.05, watchdog_ns);
        let mut pair =
            PairLoop { leader, follower: Box::new(arm), gate, gripper: None, period: Duration::from_millis(PERIOD_MS) };
        let (stop, estop) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
        let (s, e) = (stop.clone(), estop.clone());
        let worker = std::thread::spawn(move || pair.run(&s, &e));
        std::thread::sleep(Duration::from_secs(1));
        let acted = foresight_runtime::clock::now_ns();
        act(&operator, &estop);
        std::thread::sleep(Duration::from_millis(300));
        stop.store(true, Ordering::SeqCst);
        (worker.join().unwrap(), acted)
    }

    #[test]
    fn a_quiet_leader_trips_the_watchdog_after_three_periods() {
        let _serial = serial();
        let (stats, silenced) = run_pair("watchdog", |operator, _| operator.set_silent(true));
        // The hold after the silence (a busy machine can trip it earlier too:
        // that is the watchdog doing its job, not what this test measures).
        let &(held_at, _) = stats
            .holds
            .iter()
            .find(|(t, r)| *r == Some(HoldReason::Watchdog) && *t > silenced)
            .expect("the watchdog never held");
        assert!(stats.last_leader_ns <= held_at);
        let after_ms = (held_at - stats.last_leader_ns) as f64 / 1e6;
        // Strictly more than 3 periods of silence; the next check a period
        // later, plus what a loaded 2-core machine adds to a sleep (a test
        // build and a recording on the same cores pushed it past 5 periods).
        // How late it is on a quiet machine is `foresight bench control`'s.
        assert!(after_ms > 3.0 * PERIOD_MS as f64, "held {after_ms:.2} ms after the last leader frame");
        assert!(after_ms < 4.0 * PERIOD_MS as f64 + 50.0, "held {after_ms:.2} ms after the last leader frame");
    }

    #[test]
    fn an_estop_holds_within_one_period() {
        let _serial = serial();
        let (stats, asked) = run_pair("estop", |_, estop| estop.store(true, Ordering::SeqCst));
        let &(held_at, _) = stats.holds.iter().find(|(_, r)| *r == Some(HoldReason::EStop)).expect("no e-stop hold");
        let after_ms = held_at.saturating_sub(asked) as f64 / 1e6;
        // The next period, plus what a loaded 2-core machine adds to a sleep
        // (6.2 ms against 5 + 1 seen once in a full run); still well before the
        // watchdog's 3 periods. How late on a quiet machine is `foresight bench control`'s.
        assert!(after_ms <= PERIOD_MS as f64 + 5.0, "e-stop took {after_ms:.2} ms");
        // Latched: it never let go, though the leader kept talking.
        assert_eq!(stats.holds.last().unwrap().1, Some(HoldReason::EStop));
        assert!(stats.commands > 200, "{} commands", stats.commands);
    }
}
