//! End-to-end over CAN: two Piper pairs on python-can virtual buses with
//! simulated arms (`can-virtual-piper.toml`), the e-stop paths, calibration
//! and the CAN tools, through the real binary.

use std::process::{Command, Stdio};
use std::time::Duration;

use foresight_e2e::*;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn events<'a>(r: &'a serde_json::Value, what: &str) -> Vec<&'a serde_json::Value> {
    r["events"].as_array().unwrap().iter().filter(|e| e["what"] == what).collect()
}

fn can_setup(test: &str) -> TestSetup {
    TestSetup::from_asset("can-virtual-piper.toml", test, |t| t)
}

fn calibration_env(setup: &TestSetup) -> (String, String) {
    ("FORESIGHT_CALIBRATION_DIR".into(), setup.file("calibration").to_string_lossy().into_owned())
}

#[test]
fn two_piper_pairs_follow_their_leaders_at_200_hz() {
    let _serial = serial();
    let setup = can_setup("can-teleop");
    let report = setup.file("r.json");
    let (k, v) = calibration_env(&setup);
    let child = setup.spawn_env(&["--duration", "8", "--report", report.to_str().unwrap()], &[(&k, &v)]);
    let out = wait_output(child, Duration::from_secs(60));
    assert!(out.status.success(), "exit {:?}\n{}", out.status, stderr(&out));
    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{r:#}");
    for arm in ["left", "right", "leader-left", "leader-right"] {
        let s = &r["streams"][format!("foresight/{}/arm/{arm}/state", setup.name)];
        let hz = s["rate_hz"].as_f64().unwrap();
        // 200 Hz nominal; a busy 2-core machine (four nodes, each with
        // Python threads) makes a node skip an occasional late tick.
        assert!((160.0..210.0).contains(&hz), "{arm} at {hz} Hz");
        assert_eq!(s["drops"], 0, "{arm}: {s:#}");
    }
    for pair in ["leader-left->left", "leader-right->right"] {
        let t = &r["teleop"][pair];
        assert!(t["samples"].as_u64().unwrap() > 500, "{pair}: {t:#}");
        let max = t["max_error_rad"].as_f64().unwrap();
        // Typically 0.03 rad; the setup's own check is 0.2.
        assert!(max < 0.2 && max > 0.0, "{pair} tracked within {max} rad: {t:#}");
        let mean = t["mean_error_rad"].as_f64().unwrap();
        assert!(mean < 0.05, "{pair} mean error {mean} rad: {t:#}");
    }
    // The follower nodes report clean buses at exit.
    let log = stderr(&out);
    let bus_line = log.lines().find(|l| l.contains("arm `left` bus:")).expect("bus counters in the log");
    assert!(bus_line.contains("\"unknown_ids\":0") && bus_line.contains("\"malformed\":0"), "{bus_line}");
}

#[test]
fn an_estop_file_stops_every_follower_within_a_period_and_blocks_resume() {
    let _serial = serial();
    let setup = can_setup("can-estop-file");
    let (report, control) = (setup.file("r.json"), setup.file("control.txt"));
    std::fs::write(&control, "5 teleop\n").unwrap();
    let estop = foresight_runtime::bus::run_dir(&setup.name).join("estop");
    let _ = std::fs::remove_file(&estop);
    let (k, v) = calibration_env(&setup);
    let args = ["--duration", "7", "--report", report.to_str().unwrap(), "--control", control.to_str().unwrap()];
    let child = setup.spawn_env(&args, &[(&k, &v)]);
    std::thread::sleep(Duration::from_secs(3));
    std::fs::write(&estop, "").unwrap();
    let out = wait_output(child, Duration::from_secs(60));
    std::fs::remove_file(&estop).unwrap();
    assert!(out.status.success(), "exit {:?}\n{}", out.status, stderr(&out));
    let r = read_json(&report);
    let modes = events(&r, "mode estop");
    assert_eq!(modes.len(), 1, "{:#}", r["events"]);
    assert!(modes[0]["detail"].as_str().unwrap().contains("estop"), "{:#}", modes[0]);
    let acks = events(&r, "follower e-stopped");
    assert_eq!(acks.len(), 2, "both followers acknowledge: {:#}", r["events"]);
    for a in acks {
        let ms: f64 = a["detail"].as_str().unwrap().split(' ').next().unwrap().parse().unwrap();
        assert!(ms < 5.0, "e-stop took {ms} ms at 200 Hz: {a:#}");
    }
    // The script asks to resume at 5 s; the file is still there.
    assert_eq!(events(&r, "resume refused").len(), 1, "{:#}", r["events"]);
    assert!(events(&r, "mode teleop").len() == 1, "only the start: {:#}", r["events"]);
}

#[test]
fn sigusr1_estops_and_a_script_resumes() {
    let _serial = serial();
    let setup = can_setup("can-estop-signal");
    let (report, control) = (setup.file("r.json"), setup.file("control.txt"));
    std::fs::write(&control, "# resume after the signal\n4.5 teleop\n").unwrap();
    let (k, v) = calibration_env(&setup);
    let args = ["--duration", "7", "--report", report.to_str().unwrap(), "--control", control.to_str().unwrap()];
    let child = setup.spawn_env(&args, &[(&k, &v)]);
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: plain kill(2) to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGUSR1) };
    let out = wait_output(child, Duration::from_secs(60));
    assert!(out.status.success(), "exit {:?}\n{}", out.status, stderr(&out));
    let r = read_json(&report);
    let modes = events(&r, "mode estop");
    assert_eq!(modes.len(), 1, "{:#}", r["events"]);
    assert_eq!(modes[0]["detail"], "SIGUSR1");
    assert_eq!(events(&r, "follower e-stopped").len(), 2, "{:#}", r["events"]);
    let teleop = events(&r, "mode teleop");
    assert_eq!(teleop.len(), 2, "start and resume: {:#}", r["events"]);
    assert!(teleop[1]["detail"].as_str().unwrap().contains("control script"));
    // Nodes never saw the signal: nothing died.
    for (name, n) in r["nodes"].as_object().unwrap() {
        assert_eq!(n["restarts"], 0, "{name}");
    }
}

#[test]
fn a_bad_control_script_is_refused_before_anything_starts() {
    let _serial = serial();
    let setup = can_setup("can-bad-control");
    let control = setup.file("control.txt");
    std::fs::write(&control, "1 hold\n2 jump\n").unwrap();
    let out =
        wait_output(setup.spawn(&["--duration", "2", "--control", control.to_str().unwrap()]), Duration::from_secs(30));
    assert_eq!(out.status.code(), Some(2));
    let log = stderr(&out);
    assert!(log.contains("control.txt:2: unknown command `jump`"), "{log}");
    assert!(setup.processes().is_empty());
}

#[test]
fn calibrate_walks_through_and_the_leader_node_uses_it() {
    let _serial = serial();
    let setup = can_setup("can-calibrate");
    let dir = setup.file("calibration");
    // Zero, directions, then one full 6 s period of the simulated operator.
    let out = calibrate(&setup, "leader-left", &dir, &[1.0, 0.3, 6.3]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}\n{}", stderr(&out));
    let path = dir.join("sim-piper-leader-left.toml");
    assert!(text.contains(&format!("Saved {}", path.display())), "{text}");
    let cal: toml::Value = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let floats = |k: &str| -> Vec<f64> { cal[k].as_array().unwrap().iter().map(|v| v.as_float().unwrap()).collect() };
    let (lower, upper, direction) = (floats("lower"), floats("upper"), floats("direction"));
    assert_eq!(lower.len(), 7);
    assert!(direction.iter().all(|d| *d == 1.0 || *d == -1.0));
    // The operator swings J1 over ±0.3 of its ±2.618 rad half-range.
    let span = upper[0] - lower[0];
    assert!((1.3..1.6).contains(&span), "J1 range {span} rad");
    assert!(lower.iter().zip(&upper).all(|(l, u)| l < u));

    // A run picks the file up for that arm id.
    let report = setup.file("r.json");
    let child = setup.spawn_env(
        &["--duration", "3", "--report", report.to_str().unwrap()],
        &[("FORESIGHT_CALIBRATION_DIR", dir.to_str().unwrap())],
    );
    let out = wait_output(child, Duration::from_secs(60));
    let log = stderr(&out);
    assert!(log.contains(&format!("calibration {}", path.display())), "{log}");
}

#[test]
fn calibrate_quits_without_saving_when_input_ends() {
    let _serial = serial();
    let setup = can_setup("can-calibrate-eof");
    let dir = setup.file("calibration");
    let out = Command::new(bin())
        .args(["calibrate", "--setup", setup.path.to_str().unwrap(), "--arm", "left"])
        .env("FORESIGHT_CALIBRATION_DIR", &dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("input ended at the zero step; nothing saved"), "{}", stderr(&out));
    assert!(!dir.exists() || std::fs::read_dir(&dir).unwrap().next().is_none());
}

#[test]
fn can_tools_decode_and_encode_from_the_command_line() {
    let out = Command::new(bin())
        .args(["can", "decode", "--protocol", "piper", "--json", "2A6#00015F90FFFFFA24", "2A6#0001"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines[0]["message"], "joint-feedback");
    assert_eq!(lines[0]["first_joint"], 3);
    assert!((lines[0]["positions_rad"][0].as_f64().unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    assert_eq!(lines[1]["error"], "0x2a6: 2 data bytes, expected 8");

    let out = Command::new(bin())
        .args(["can", "encode", "--protocol", "damiao", "--model", "DM4310", "mit", "slave_id=1"])
        .output()
        .unwrap();
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "001#7FFF7FF0000007FF");
    let out = Command::new(bin()).args(["can", "decode", "--protocol", "piper", "nonsense"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("not a frame (expected ID#HEX"), "{}", stderr(&out));
}

#[test]
fn can_setups_with_mistakes_say_which_field() {
    let cases = [
        (
            "can = { interface = \"virtual\", channel = \"piper-left\", simulate = true }",
            "can = { interface = \"virtual\", channel = \"piper-left\" }",
            "set `can.simulate = true`",
        ),
        (
            "can = { interface = \"virtual\", channel = \"piper-right\", simulate = true }",
            "can = { interface = \"socketcan\", channel = \"can1\", simulate = true }",
            "not on `socketcan`",
        ),
    ];
    for (from, to, want) in cases {
        let setup = TestSetup::from_asset("can-virtual-piper.toml", "can-bad-setup", |t| t.replacen(from, to, 1));
        let out = wait_output(setup.spawn(&["--duration", "1"]), Duration::from_secs(30));
        assert_eq!(out.status.code(), Some(2), "{to}");
        let log = stderr(&out);
        assert!(log.contains("setup.toml:") && log.contains(want), "{log}");
    }
}

#[test]
fn a_follower_that_stops_answering_holds_reports_and_recovers() {
    let _serial = serial();
    let setup = TestSetup::from_asset("can-virtual-piper.toml", "can-dropout", |t| {
        t.replacen(
            "can = { interface = \"virtual\", channel = \"piper-left\", simulate = true }",
            "can = { interface = \"virtual\", channel = \"piper-left\", simulate = true, simulate_dropout_s = [3.0, 0.5] }",
            1,
        )
    });
    let report = setup.file("r.json");
    let (k, v) = calibration_env(&setup);
    let child = setup.spawn_env(&["--duration", "7", "--report", report.to_str().unwrap()], &[(&k, &v)]);
    let out = wait_output(child, Duration::from_secs(60));
    let log = stderr(&out);
    assert!(out.status.success(), "a recovered fault is not a failure: {:?}\n{log}", out.status);
    let r = read_json(&report);
    let faults = events(&r, "arm fault");
    assert_eq!(faults.len(), 1, "{:#}", r["events"]);
    assert_eq!(faults[0]["node"], "left");
    assert_eq!(events(&r, "arm fault cleared").len(), 1, "{:#}", r["events"]);
    assert!(log.contains("arm `left` fault: no feedback for"), "the node says why: {log}");
    let t = &r["teleop"]["leader-left->left"];
    // 0.5 s of silence at 200 Hz, minus the 100 ms it takes to call it a fault.
    let n = t["fault_states"].as_u64().unwrap();
    assert!((50..=110).contains(&n), "{n} fault states: {t:#}");
    assert_eq!(r["teleop"]["leader-right->right"]["fault_states"], 0);
}

#[test]
fn a_damiao_arm_follows_in_mit_mode() {
    let _serial = serial();
    let setup = TestSetup::from_asset("can-virtual-damiao.toml", "can-damiao", |t| t);
    let report = setup.file("r.json");
    let (k, v) = calibration_env(&setup);
    let child = setup.spawn_env(&["--duration", "7", "--report", report.to_str().unwrap()], &[(&k, &v)]);
    let out = wait_output(child, Duration::from_secs(60));
    assert!(out.status.success(), "exit {:?}\n{}", out.status, stderr(&out));
    let r = read_json(&report);
    let t = &r["teleop"]["leader->arm"];
    assert!(t["samples"].as_u64().unwrap() > 500, "{t:#}");
    let max = t["max_error_rad"].as_f64().unwrap();
    assert!(max < 0.2, "tracked within {max} rad: {t:#}");
    assert_eq!(t["fault_states"], 0, "{t:#}");
}
