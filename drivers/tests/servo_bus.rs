//! The servo bus over a simulated chain on a pseudo-terminal: the driver
//! opens the pty as it would a U2D2 or a Feetech board, and the simulated
//! motors answer in the real protocol.

use std::time::{Duration, Instant};

use foresight_drivers::servo::{dynamixel, feetech, BusError, Protocol, ServoBus, SimMotor, SimulatedChain};

const XM430: u16 = 1020;
/// The simulated chain is a thread that may wait for a core while the
/// suite's other tests run: a deadline that holds then (a real chain answers
/// within a millisecond).
const UNDER_LOAD: Duration = Duration::from_millis(250);

fn dynamixel_arm() -> (SimulatedChain, ServoBus) {
    let motors = (1..=7).map(|id| SimMotor::new(id, XM430, 2048.0)).collect();
    let chain = SimulatedChain::start(Protocol::Dynamixel, motors).unwrap();
    let mut bus = ServoBus::open(chain.path(), 1_000_000, Protocol::Dynamixel).unwrap();
    bus.reply_timeout = UNDER_LOAD;
    (chain, bus)
}

fn positions(bus: &mut ServoBus, ids: &[u8], size: u8, decode: impl Fn(&[u8]) -> i64) -> Vec<i64> {
    let field = match bus.protocol() {
        Protocol::Dynamixel => dynamixel::table::PRESENT_POSITION,
        Protocol::Feetech => (feetech::table::PRESENT_POSITION.0.into(), size),
    };
    bus.sync_read(field, ids).unwrap().iter().map(|r| decode(&r.data)).collect()
}

#[test]
fn a_dynamixel_arm_pings_reads_and_follows_its_goals() {
    let (_chain, mut bus) = dynamixel_arm();
    let ids: Vec<u8> = (1..=7).collect();
    for &id in &ids {
        assert_eq!(bus.ping(id).unwrap(), XM430, "motor {id}");
    }
    let decode = |b: &[u8]| i64::from(i32::from_le_bytes(b.try_into().unwrap()));
    assert_eq!(positions(&mut bus, &ids, 4, decode), vec![2048; 7]);
    for &id in &ids {
        bus.write(id, dynamixel::table::TORQUE_ENABLE, 1).unwrap();
    }
    // Goals either side of zero (multi-turn positions are signed).
    let goals: Vec<(u8, i64)> = ids.iter().map(|&id| (id, 2048 - 700 * i64::from(id))).collect();
    bus.sync_write(dynamixel::table::GOAL_POSITION, &goals).unwrap();
    let start = Instant::now();
    let want: Vec<i64> = goals.iter().map(|g| g.1).collect();
    loop {
        let now = positions(&mut bus, &ids, 4, decode);
        if now == want {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(5), "positions {now:?}, goals {want:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    let c = bus.counters();
    assert!(c.packets_in >= 7 + 7 + 7 && c.timeouts == 0 && c.checksum_errors == 0, "{c:?}");
}

#[test]
fn a_feetech_arm_reads_sign_magnitude_positions() {
    let motors = (1..=6).map(|id| SimMotor::new(id, feetech::STS3215_MODEL_NUMBER, 100.0 * f64::from(id))).collect();
    let chain = SimulatedChain::start(Protocol::Feetech, motors).unwrap();
    let mut bus = ServoBus::open(chain.path(), 1_000_000, Protocol::Feetech).unwrap();
    bus.reply_timeout = UNDER_LOAD;
    let ids: Vec<u8> = (1..=6).collect();
    assert_eq!(bus.ping(3).unwrap(), feetech::STS3215_MODEL_NUMBER);
    let decode = |b: &[u8]| i64::from(feetech::from_sign_magnitude(u16::from_le_bytes([b[0], b[1]]), 15));
    assert_eq!(positions(&mut bus, &ids, 2, decode), vec![100, 200, 300, 400, 500, 600]);
    let torque = (feetech::table::TORQUE_ENABLE.0.into(), 1);
    for &id in &ids {
        bus.write(id, torque, 1).unwrap();
    }
    let goal = (feetech::table::GOAL_POSITION.0.into(), 2);
    let raw = |v: i32| i64::from(feetech::to_sign_magnitude(v, 15).unwrap());
    bus.sync_write(goal, &ids.iter().map(|&id| (id, raw(-50 * i32::from(id)))).collect::<Vec<_>>()).unwrap();
    let want: Vec<i64> = ids.iter().map(|&id| -50 * i64::from(id)).collect();
    let start = Instant::now();
    while positions(&mut bus, &ids, 2, decode) != want {
        assert!(start.elapsed() < Duration::from_secs(5), "{:?}", positions(&mut bus, &ids, 2, decode));
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_silent_motor_a_corrupt_burst_and_a_hardware_error_are_named() {
    let (chain, mut bus) = dynamixel_arm();
    let ids: Vec<u8> = (1..=7).collect();
    let field = dynamixel::table::PRESENT_POSITION;

    chain.with(|c| c.motors[4].silent = true);
    match bus.sync_read(field, &ids) {
        Err(e @ BusError::Timeout { id: 5, .. }) => {
            let text = e.to_string();
            assert!(
                text.contains(&chain.path().display().to_string()) && text.contains("motor 5 did not answer"),
                "{text}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(bus.counters().timeouts, 1);
    chain.with(|c| c.motors[4].silent = false);
    assert_eq!(bus.sync_read(field, &ids).unwrap().len(), 7, "back once it answers again");

    // A burst: each corrupted reply fails its read (and is counted); the
    // rest of that read's replies are dropped with it, not misread.
    for k in 1..=3 {
        chain.with(|c| c.corrupt_replies = 1);
        match bus.sync_read(field, &ids) {
            Err(BusError::Packet { source, .. }) => assert!(source.to_string().contains("checksum"), "{source}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(bus.counters().checksum_errors, k, "{:?}", bus.counters());
    }
    assert_eq!(bus.sync_read(field, &ids).unwrap().len(), 7, "clean after the burst");

    // Overload on motor 3: the alert bit comes with valid data; the error status says why.
    chain.with(|c| {
        c.motors[2].hardware_error = 1 << 5;
        c.motors[2].set_field(dynamixel::table::HARDWARE_ERROR_STATUS.0 as usize, &[1 << 5]);
    });
    let replies = bus.sync_read(field, &ids).unwrap();
    assert_eq!(replies[2].error, 0x80, "{replies:?}");
    let bits = bus.read(3, dynamixel::table::HARDWARE_ERROR_STATUS).unwrap()[0];
    assert_eq!(dynamixel::hardware_errors(bits), vec!["overload"]);
    assert!(bus.counters().error_statuses >= 2);
}

#[test]
fn a_port_that_vanishes_fails_every_transaction_and_says_so() {
    let (mut chain, mut bus) = dynamixel_arm();
    let ids: Vec<u8> = (1..=7).collect();
    let field = dynamixel::table::PRESENT_POSITION;
    assert_eq!(bus.sync_read(field, &ids).unwrap().len(), 7);
    chain.vanish();
    for _ in 0..3 {
        match bus.sync_read(field, &ids) {
            Err(e @ BusError::Io { .. }) => {
                let text = e.to_string();
                assert!(
                    text.contains(&chain.path().display().to_string()) && text.contains("the port is gone"),
                    "{text}"
                );
            }
            other => panic!("a gone port must fail as I/O, not look like a silent motor: {other:?}"),
        }
    }
}

#[test]
fn opening_a_follower_holds_it_where_it_is_whatever_its_goal_register_held() {
    use foresight_drivers::calibration::Calibration;
    use foresight_drivers::servo::{ServoArm, ServoJoint};
    use foresight_drivers::{Arm, JointLimits};
    let mut motors: Vec<SimMotor> = (1..=3).map(|id| SimMotor::new(id, XM430, 2048.0)).collect();
    // A goal left from another session, 1000 ticks (88°) away.
    let far = (3048i32).to_le_bytes();
    motors.iter_mut().for_each(|m| m.set_field(dynamixel::table::GOAL_POSITION.0 as usize, &far));
    let chain = SimulatedChain::start(Protocol::Dynamixel, motors).unwrap();
    let mut bus = ServoBus::open(chain.path(), 1_000_000, Protocol::Dynamixel).unwrap();
    bus.reply_timeout = UNDER_LOAD;
    let joints = (1..=3).map(|id| ServoJoint { id, model: "XM430-W350".into(), current_limit: None }).collect();
    let limits = JointLimits::new(vec![-3.0; 3], vec![3.0; 3]).unwrap();
    let mut arm = ServoArm::open(bus, joints, Calibration::identity("x", &limits), true).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let q = arm.read(0).position;
    assert!(q.iter().all(|v| v.abs() < 0.01), "the arm stayed at its centre: {q:?}");
}

#[test]
fn torque_off_reaches_every_motor_that_answers_and_torque_on_holds_where_the_arm_is() {
    use foresight_drivers::calibration::Calibration;
    use foresight_drivers::servo::{ServoArm, ServoJoint};
    use foresight_drivers::{Arm, JointLimits};

    let motors = (1..=3).map(|id| SimMotor::new(id, XM430, 2048.0)).collect();
    let chain = SimulatedChain::start(Protocol::Dynamixel, motors).unwrap();
    let mut bus = ServoBus::open(chain.path(), 1_000_000, Protocol::Dynamixel).unwrap();
    bus.reply_timeout = UNDER_LOAD;
    let joints: Vec<ServoJoint> =
        (1..=3).map(|id| ServoJoint { id, model: "XM430-W350".into(), current_limit: None }).collect();
    let limits = JointLimits::new(vec![-3.0; 3], vec![3.0; 3]).unwrap();
    let mut arm = ServoArm::open(bus, joints, Calibration::identity("arm", &limits), true).unwrap();
    let torque = |chain: &SimulatedChain| -> Vec<u8> {
        let at = dynamixel::table::TORQUE_ENABLE.0 as usize;
        chain.with(|c| c.motors.iter().map(|m| m.read_field(at, 1)[0]).collect())
    };
    assert_eq!(torque(&chain), vec![1, 1, 1]);

    chain.with(|c| c.motors[1].silent = true);
    let e = arm.torque_off().unwrap_err().to_string();
    assert!(e.contains("motor 2 did not answer"), "names the motor it could not confirm: {e}");
    let t = torque(&chain);
    assert_eq!((t[0], t[2]), (0, 0), "the others went limp: {t:?}");

    // Limp, the arm is moved by hand; torque comes back where it now is.
    chain.with(|c| {
        c.motors[1].silent = false;
        c.motors[0].position = 2500.0;
    });
    arm.torque_off().unwrap();
    arm.torque_on_here().unwrap();
    assert_eq!(torque(&chain), vec![1, 1, 1]);
    let goal_at = dynamixel::table::GOAL_POSITION.0 as usize;
    let goal = chain.with(|c| i32::from_le_bytes(c.motors[0].read_field(goal_at, 4).try_into().unwrap()));
    assert_eq!(goal, 2500, "the goal is where the arm was left, not where it was");
}
