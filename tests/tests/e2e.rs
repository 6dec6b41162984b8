//! End-to-end: real `foresight run` processes on the stand-in setup.

use std::time::Duration;

use foresight_e2e::*;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn assert_clean(setup: &TestSetup) {
    assert!(
        eventually(Duration::from_secs(3), || setup.processes().is_empty()),
        "processes left behind: {:?}",
        setup.processes()
    );
    assert_eq!(setup.shm_files(), Vec::<String>::new(), "shared memory left behind");
}

#[test]
fn headless_run_tracks_the_leader_and_records() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "headless", |t| t);
    let (report, rrd) = (setup.file("r.json"), setup.file("r.rrd"));
    let child =
        setup.spawn(&["--duration", "10", "--report", report.to_str().unwrap(), "--rrd", rrd.to_str().unwrap()]);
    let out = wait_output(child, Duration::from_secs(60));
    let log = stderr(&out);
    assert!(out.status.success(), "exit {:?}\n{log}", out.status);

    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{r:#}");
    assert!(r["duration_s"].as_f64().unwrap() >= 10.0);
    let cam = &r["streams"][format!("foresight/{}/camera/top/frame", setup.name)];
    assert_eq!(cam["drops"], 0, "{cam:#}");
    assert!(cam["messages"].as_u64().unwrap() >= 250, "30 fps for 10 s: {cam:#}");
    assert!(cam["latency_us"]["p99"].as_f64().unwrap() > 0.0);
    for arm in ["left", "right"] {
        let s = &r["streams"][format!("foresight/{}/arm/{arm}/state", setup.name)];
        let hz = s["rate_hz"].as_f64().unwrap();
        assert!((45.0..55.0).contains(&hz), "{arm} at {hz} Hz");
    }
    for pair in ["leader-left->left", "leader-right->right"] {
        let t = &r["teleop"][pair];
        assert!(t["samples"].as_u64().unwrap() > 200, "{pair}: {t:#}");
        let max = t["max_error_rad"].as_f64().unwrap();
        assert!(max < 0.2, "{pair} tracked within {max} rad");
        assert!(max > 0.0, "the leader moves, so the follower lags a little");
    }
    for (name, n) in r["nodes"].as_object().unwrap() {
        assert_eq!(n["restarts"], 0, "{name}");
        assert_eq!(n["exit"], "stopped", "{name}");
    }
    assert_eq!(r["files"]["rrd"], rrd.to_str().unwrap());

    let entities = rrd_entities(&rrd);
    let rows = |suffix: &str| entities.iter().filter(|(k, _)| k.ends_with(suffix)).map(|(_, v)| *v).sum::<usize>();
    assert!(rows("cameras/top") >= 40, "images at 5 Hz: {entities:?}");
    assert!(rows("arms/left/q0") >= 400, "follower joints at 50 Hz: {entities:?}");
    assert!(rows("arms/leader-left/q0") >= 400, "leader joints: {entities:?}");
    assert_clean(&setup);
}

#[test]
fn a_killed_node_is_restarted_while_the_followers_hold() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "sigkill-node", |t| t);
    let report = setup.file("r.json");
    let child = setup.spawn(&["--duration", "9", "--report", report.to_str().unwrap()]);
    assert!(eventually(Duration::from_secs(10), || setup.node_pid("leader-left").is_some()));
    std::thread::sleep(Duration::from_secs(4));
    let pid = setup.node_pid("leader-left").unwrap();
    let killed_ns = foresight_runtime::clock::now_ns();
    // SAFETY: plain kill(2) of the leader node.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let out = wait_output(child, Duration::from_secs(60));
    let log = stderr(&out);
    assert!(out.status.success(), "exit {:?}\n{log}", out.status);

    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{r:#}");
    let node = &r["nodes"]["leader-left"];
    assert_eq!(node["restarts"], 1, "{node:#}");
    assert!(node["history"][0].as_str().unwrap().starts_with("killed by SIGKILL"), "{node:#}");
    let events = r["events"].as_array().unwrap();
    let at = |what: &str, node: &str| {
        events
            .iter()
            .find(|e| e["what"].as_str().unwrap().starts_with(what) && e["node"] == node)
            .map(|e| e["t_s"].as_f64().unwrap())
    };
    let down = at("node down", "leader-left").expect("the death is noticed");
    let killed = (killed_ns - r["start_monotonic_ns"].as_u64().unwrap()) as f64 / 1e9;
    assert!(down - killed < 0.1, "noticed {:.3} s after the kill", down - killed);
    for arm in ["left", "right"] {
        let held = at("follower holds", arm).unwrap_or_else(|| panic!("{arm} never held: {events:#?}"));
        assert!(held >= down && held - down < 0.5, "{arm} held {:.3} s after the kill", held - down);
    }
    let back = at("node back", "leader-left").expect("the node comes back");
    let teleop =
        events.iter().filter(|e| e["what"] == "mode teleop").map(|e| e["t_s"].as_f64().unwrap()).next_back().unwrap();
    // hold_after_restart_s = 1 by default: no yank from a fresh leader.
    assert!(teleop >= back + 0.99, "teleop resumes {:.3} s after the node is back", teleop - back);
    assert!(r["teleop"]["leader-left->left"]["held_states"].as_u64().unwrap() > 0);
    assert_clean(&setup);
}

#[test]
fn sigterm_stops_every_node_and_leaves_nothing() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "sigterm", |t| t);
    let report = setup.file("r.json");
    let child = setup.spawn(&["--report", report.to_str().unwrap()]);
    assert!(eventually(Duration::from_secs(10), || setup.processes().len() == 6), "{:?}", setup.processes());
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: plain kill(2) of the launcher.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = wait_output(child, Duration::from_secs(30));
    assert!(out.status.success(), "{}", stderr(&out));
    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{r:#}");
    for (name, n) in r["nodes"].as_object().unwrap() {
        assert_eq!(n["exit"], "stopped", "{name}");
    }
    assert_clean(&setup);
}

#[test]
fn after_the_launcher_is_killed_the_next_run_starts_cleanly() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "sigkill-launcher", |t| t);
    let child = setup.spawn(&[]);
    assert!(eventually(Duration::from_secs(10), || setup.processes().len() == 6));
    std::thread::sleep(Duration::from_secs(2));
    // SAFETY: plain kill(2) of the launcher.
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    let _ = wait_output(child, Duration::from_secs(10));
    // The nodes notice their parent died and stop on their own.
    assert!(eventually(Duration::from_secs(5), || setup.processes().is_empty()), "orphans: {:?}", setup.processes());
    assert!(!setup.shm_files().is_empty(), "a SIGKILLed launcher leaves its own shared memory behind");

    let report = setup.file("r.json");
    let out =
        wait_output(setup.spawn(&["--duration", "3", "--report", report.to_str().unwrap()]), Duration::from_secs(40));
    let log = stderr(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("left by an earlier run"), "{log}");
    assert_eq!(read_json(&report)["ok"], true);
    assert_clean(&setup);
}

#[test]
fn a_second_run_of_the_same_setup_is_refused() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "twice", |t| t);
    let first = setup.spawn(&["--duration", "4"]);
    assert!(eventually(Duration::from_secs(10), || setup.processes().len() == 6));
    let second = wait_output(setup.spawn(&["--duration", "1"]), Duration::from_secs(20));
    assert_eq!(second.status.code(), Some(2));
    assert!(stderr(&second).contains("another `foresight run` of setup"), "{}", stderr(&second));
    assert!(wait_output(first, Duration::from_secs(30)).status.success());
    assert_clean(&setup);
}

#[test]
fn a_stalled_stream_fails_the_run() {
    let _serial = serial();
    // The camera node is stopped (SIGSTOP) for longer than checks.stall_ms.
    let setup = TestSetup::from_asset("standin.toml", "stall", |t| t);
    let report = setup.file("r.json");
    let child = setup.spawn(&["--duration", "5", "--report", report.to_str().unwrap()]);
    assert!(eventually(Duration::from_secs(10), || setup.node_pid("top").is_some()));
    std::thread::sleep(Duration::from_secs(2));
    let pid = setup.node_pid("top").unwrap();
    // SAFETY: plain kill(2).
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1200));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let out = wait_output(child, Duration::from_secs(40));
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let r = read_json(&report);
    assert_eq!(r["ok"], false);
    let failures = r["failures"].to_string();
    assert!(failures.contains("camera/top/frame") && failures.contains("stalled"), "{failures}");
    assert_clean(&setup);
}

#[test]
fn a_node_that_may_not_restart_fails_the_run() {
    let _serial = serial();
    // The right leader may not come back: its death ends the run, not ok.
    let setup = TestSetup::from_asset("standin.toml", "never", |t| {
        t.replace("period_s = 5.0\n", "period_s = 5.0\nrestart = \"never\"\n")
    });
    let report = setup.file("r.json");
    let child = setup.spawn(&["--duration", "20", "--report", report.to_str().unwrap()]);
    assert!(eventually(Duration::from_secs(10), || setup.node_pid("leader-right").is_some()));
    std::thread::sleep(Duration::from_secs(2));
    // SAFETY: plain kill(2).
    unsafe { libc::kill(setup.node_pid("leader-right").unwrap(), libc::SIGKILL) };
    let out = wait_output(child, Duration::from_secs(30));
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let r = read_json(&report);
    assert_eq!(r["ok"], false);
    assert!(r["duration_s"].as_f64().unwrap() < 10.0, "the run ends at once");
    let failure = r["failures"][0].as_str().unwrap();
    assert_eq!(failure, "node `leader-right` killed by SIGKILL (restart = \"never\")");
    assert_eq!(r["nodes"]["leader-right"]["restarts"], 0);
    assert_clean(&setup);
}

#[test]
fn restarts_are_a_rate_not_a_lifetime_budget() {
    let _serial = serial();
    // One restart per 3 s: kills 3.5 s apart are all survived; two within
    // 3 s end the run, and the failure says why.
    let setup = TestSetup::from_asset("standin.toml", "restart-rate", |t| {
        t.replace("period_s = 5.0\n", "period_s = 5.0\nmax_restarts = 1\nrestart_window_s = 3.0\n")
    });
    let report = setup.file("r.json");
    let child = setup.spawn(&["--duration", "30", "--report", report.to_str().unwrap()]);
    let kill = || {
        assert!(eventually(Duration::from_secs(10), || setup.node_pid("leader-right").is_some()));
        // SAFETY: plain kill(2) of the test's own node.
        unsafe { libc::kill(setup.node_pid("leader-right").unwrap(), libc::SIGKILL) };
    };
    std::thread::sleep(Duration::from_secs(2));
    for _ in 0..3 {
        kill();
        std::thread::sleep(Duration::from_millis(3500));
    }
    // The fourth comes 1.5 s after the third restart: over the rate.
    kill();
    std::thread::sleep(Duration::from_millis(1500));
    kill();
    let out = wait_output(child, Duration::from_secs(30));
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let r = read_json(&report);
    assert_eq!(r["nodes"]["leader-right"]["restarts"], 4, "{:#}", r["nodes"]["leader-right"]);
    let failure = r["failures"][0].as_str().unwrap();
    assert!(
        failure.starts_with("node `leader-right` killed by SIGKILL after 1 restarts within 3 s")
            && failure.contains("4 in the run"),
        "{failure}"
    );
    assert_clean(&setup);
}
