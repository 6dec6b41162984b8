//! End-to-end over serial servos: ALOHA's Dynamixel pairs and an SO-101's
//! Feetech pair, each arm a simulated servo chain behind a pseudo-terminal
//! (`servo-sim-*.toml`), through the real binary: teleop at 50 Hz, clean
//! buses, and a motor that stops answering.

use std::process::Command;
use std::time::Duration;

use foresight_e2e::*;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn bus_line<'a>(log: &'a str, who: &str) -> &'a str {
    log.lines().find(|l| l.contains(&format!("{who} bus:"))).unwrap_or_else(|| panic!("no `{who} bus:` line in\n{log}"))
}

fn teleop_run(asset: &str, test: &str, hz: f64, pairs: &[&str], arms: &[&str]) {
    let _serial = serial();
    let setup = TestSetup::from_asset(asset, test, |t| t.replacen("control_hz = 50", &format!("control_hz = {hz}"), 1));
    let report = setup.file("r.json");
    let out =
        wait_output(setup.spawn(&["--duration", "6", "--report", report.to_str().unwrap()]), Duration::from_secs(60));
    let log = stderr(&out);
    assert!(out.status.success(), "exit {:?}\n{log}", out.status);
    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{r:#}");
    for arm in arms {
        let s = &r["streams"][format!("foresight/{}/arm/{arm}/state", setup.name)];
        let got = s["rate_hz"].as_f64().unwrap();
        assert!((0.8 * hz..1.1 * hz).contains(&got), "{arm} at {got} Hz, not {hz}: {s:#}");
    }
    for pair in pairs {
        let t = &r["teleop"][*pair];
        // About 3 s outside the settle windows; at 200 Hz a busy second costs a few hundred.
        assert!(t["samples"].as_u64().unwrap() as f64 > 2.0 * hz, "{pair}: {t:#}");
        let max = t["max_error_rad"].as_f64().unwrap();
        assert!(max < 0.15, "{pair} tracked within {max} rad: {t:#}");
        assert_eq!(t["fault_states"], 0, "{pair}: {t:#}");
    }
    for who in arms {
        let kind = if who.starts_with("leader") { "leader" } else { "arm" };
        let line = bus_line(&log, &format!("{kind} `{who}`"));
        assert!(line.contains("\"timeouts\":0") && line.contains("\"checksum_errors\":0"), "{line}");
    }
}

#[test]
fn two_dynamixel_pairs_follow_their_leaders() {
    teleop_run(
        "servo-sim-aloha.toml",
        "servo-aloha",
        50.0,
        &["leader-left->left", "leader-right->right"],
        &["left", "right", "leader-left", "leader-right"],
    );
}

#[test]
fn an_so101_feetech_pair_follows_its_leader() {
    teleop_run("servo-sim-so101.toml", "servo-so101", 50.0, &["leader->follower"], &["follower", "leader"]);
}

/// 200 Hz: four times ALOHA's rate, what a Dynamixel chain at 1 Mbps
/// carries with room (`bench servo`: 571 Hz by the bytes); every process of
/// the run shares the 2 cores here.
#[test]
fn two_dynamixel_pairs_follow_their_leaders_at_200_hz() {
    teleop_run(
        "servo-sim-aloha.toml",
        "servo-aloha-200",
        200.0,
        &["leader-left->left", "leader-right->right"],
        &["left", "right", "leader-left", "leader-right"],
    );
}

/// The left follower's wrist_rotate (id 8) goes silent 2 s into a 6 s run,
/// for 1 s; `on_fault` is the left arm's. Checks what holds either way
/// (the line naming the motor, nothing else stops) and returns the fault
/// line and the log.
fn dropout_run(test: &str, on_fault: &str) -> (String, String) {
    let _serial = serial();
    let setup = TestSetup::from_asset("servo-sim-aloha.toml", test, |t| {
        t.replacen(
            "servo = { port = \"\", baud = 1000000, simulate = true }",
            "servo = { port = \"\", baud = 1000000, simulate = true, simulate_dropout_s = [2.0, 1.0], simulate_dropout_id = 8 }",
            1,
        )
        .replacen("max_step = 0.1\n", &format!("max_step = 0.1\non_fault = \"{on_fault}\"\n"), 1)
    });
    let report = setup.file("r.json");
    let out =
        wait_output(setup.spawn(&["--duration", "6", "--report", report.to_str().unwrap()]), Duration::from_secs(60));
    let log = stderr(&out);
    // (A loaded 2-core machine can add a late reply of another motor first.)
    let fault = log
        .lines()
        .find(|l| l.contains("arm `left` fault:") && l.contains("motor 8 did not answer"))
        .unwrap_or_else(|| panic!("no fault line for motor 8:\n{log}"));
    assert!(fault.contains("/dev/pts/"), "{fault}");
    assert!(log.contains("arm `left` fault cleared"), "{log}");
    let r = read_json(&report);
    // Nothing else stops: the right pair never noticed, the left one held and came back.
    assert_eq!(r["teleop"]["leader-right->right"]["fault_states"], 0, "{:#}", r["teleop"]);
    let left = &r["teleop"]["leader-left->left"];
    assert!(left["fault_states"].as_u64().unwrap() >= 10, "about 50 states in the second of silence: {left:#}");
    for n in ["left", "right", "leader-left", "leader-right"] {
        assert_eq!(r["nodes"][n]["restarts"], 0, "{n}: {:#}", r["nodes"]);
    }
    assert!(bus_line(&log, "arm `left`").contains("\"timeouts\":"), "{log}");
    (fault.to_string(), log)
}

#[test]
fn a_follower_motor_that_stops_answering_is_named_and_the_arm_holds_until_it_answers() {
    let (fault, _) = dropout_run("servo-dropout", "hold");
    assert!(fault.contains("; holding"), "{fault}");
}

#[test]
fn with_on_fault_torque_off_a_faulted_follower_goes_limp_and_comes_back_where_it_is() {
    let (fault, log) = dropout_run("servo-torque-off", "torque-off");
    // Motor 8 is the silent one: it cannot confirm the torque-off, the other six do.
    assert!(fault.contains("torque off") || fault.contains("torque stays off"), "{fault}");
    assert!(log.contains("arm `left` fault cleared; torque on where the arm is now"), "{log}");
}

#[test]
fn calibrate_walks_a_servo_leader_through_and_the_run_uses_it() {
    let _serial = serial();
    let setup = TestSetup::from_asset("servo-sim-so101.toml", "servo-calibrate", |t| t);
    let dir = setup.file("calibration");
    // Zero, directions, then one full 5 s period of the simulated operator's waves.
    let out = calibrate(&setup, "leader", &dir, &[1.0, 0.4, 5.3]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}\n{}", stderr(&out));
    assert!(text.contains("Feetech servos on /dev/pts/"), "{text}");
    let path = dir.join("leader.toml");
    assert!(text.contains(&format!("Saved {}", path.display())), "{text}");
    let cal: toml::Value = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let floats = |k: &str| -> Vec<f64> { cal[k].as_array().unwrap().iter().map(|v| v.as_float().unwrap()).collect() };
    let (lower, upper) = (floats("lower"), floats("upper"));
    assert_eq!(lower.len(), 6);
    // The waves swing shoulder_pan over ±0.3 of its ±1.9 rad half-range: about 1.1 rad.
    let span = upper[0] - lower[0];
    assert!((0.9..1.3).contains(&span), "shoulder_pan range {span} rad: {text}");

    let report = setup.file("r.json");
    let child = setup.spawn_env(
        &["--duration", "2", "--report", report.to_str().unwrap()],
        &[("FORESIGHT_CALIBRATION_DIR", dir.to_str().unwrap())],
    );
    let out = wait_output(child, Duration::from_secs(60));
    assert!(stderr(&out).contains(&format!("calibration {}", path.display())), "{}", stderr(&out));
}

#[test]
fn a_lerobot_calibration_imports_by_motor_id() {
    let setup = TestSetup::from_asset("servo-sim-so101.toml", "servo-import", |t| t);
    let dir = setup.file("calibration");
    let json = setup.file("so101_leader.json");
    // As LeRobot writes it: per motor name, id, drive mode, homing offset, range in ticks.
    let names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"];
    let motors: Vec<String> = names
        .iter()
        .enumerate()
        .map(|(k, n)| {
            let (lo, hi) = (1000 + 10 * k, 3000 + 20 * k);
            format!(
                r#""{n}": {{"id": {}, "drive_mode": {}, "homing_offset": -12, "range_min": {lo}, "range_max": {hi}}}"#,
                k + 1,
                k % 2
            )
        })
        .collect();
    std::fs::write(&json, format!("{{{}}}", motors.join(", "))).unwrap();
    let import = |file: &std::path::Path| {
        Command::new(bin())
            .args(["calibrate", "--setup", setup.path.to_str().unwrap(), "--arm", "leader", "--import-lerobot"])
            .arg(file)
            .env("FORESIGHT_CALIBRATION_DIR", &dir)
            .output()
            .unwrap()
    };
    let out = import(&json);
    assert!(out.status.success(), "{}", stderr(&out));
    let cal: toml::Value = toml::from_str(&std::fs::read_to_string(dir.join("leader.toml")).unwrap()).unwrap();
    let floats = |k: &str| -> Vec<f64> { cal[k].as_array().unwrap().iter().map(|v| v.as_float().unwrap()).collect() };
    let tick = std::f64::consts::TAU / 4096.0;
    // shoulder_pan: zero at the middle of 1000…3000 ticks (48 below the motor's centre), ±1000 ticks.
    assert!((floats("zero_offset")[0] + 48.0 * tick).abs() < 1e-6, "{cal}");
    assert!((floats("upper")[0] - 1000.0 * tick).abs() < 1e-5 && (floats("lower")[0] + 1000.0 * tick).abs() < 1e-5);
    assert_eq!(floats("direction"), vec![1.0, -1.0, 1.0, -1.0, 1.0, -1.0]);
    // A file without the arm's motor 6 names what it has.
    std::fs::write(&json, format!("{{{}}}", motors[..5].join(", "))).unwrap();
    let out = import(&json);
    assert_eq!(out.status.code(), Some(2));
    let log = stderr(&out);
    assert!(log.contains("no motor with id 6 (joint 5 of `leader`)") && log.contains("shoulder_pan (1)"), "{log}");
}
