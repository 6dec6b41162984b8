//! Two hosts on one machine: the workstation's world and the policy host
//! are two runs, two iceoryx2 worlds, bridged over Zenoh on localhost TCP.

use std::process::Child;
use std::time::{Duration, Instant};

use foresight_e2e::*;

/// The workstation side and its policy host, on a port of their own.
struct Split {
    ws: TestSetup,
    host: TestSetup,
}

fn split(test: &str, edit_ws: impl FnOnce(String) -> String) -> Split {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let ws = TestSetup::from_asset("sim-transfer-cube-remote-policy.toml", test, |t| {
        edit_ws(t.replace("tcp/127.0.0.1:7447", &endpoint))
    });
    let world = ws.path.display().to_string();
    let host = TestSetup::from_asset("policy-host.toml", &format!("{test}-host"), |t| {
        t.replace("tcp/0.0.0.0:7447", &endpoint)
            .replace("world = \"sim-transfer-cube-remote-policy.toml\"", &format!("world = \"{world}\""))
    });
    Split { ws, host }
}

/// The policy host, then one workstation episode with an operator's
/// control script; returns both runs, when the workstation started and
/// where its report goes.
fn one_episode_with_control(
    s: &Split,
    script: &str,
    host_env: &[(&str, &str)],
) -> (Child, Child, Instant, std::path::PathBuf) {
    let control = s.ws.file("control.txt");
    std::fs::write(&control, script).unwrap();
    let host = s.host.spawn_env(&["--duration", "120"], host_env);
    let report = s.ws.file("report.json");
    let started = Instant::now();
    let ws =
        s.ws.spawn(&["--episodes", "1", "--control", control.to_str().unwrap(), "--report", report.to_str().unwrap()]);
    (host, ws, started, report)
}

fn stop(child: &Child) {
    // SAFETY: plain kill(2): SIGTERM asks the run to stop and write its report.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
}

/// The workstation's run, then the host's (stopped once the workstation
/// is done); a workstation that hangs panics with both sides' stderr.
fn finish(ws: Child, host: Child, timeout: Duration) -> (std::process::Output, std::process::Output) {
    let ws_out = try_wait_output(ws, timeout);
    stop(&host);
    let host_out = wait_output(host, Duration::from_secs(30));
    match ws_out {
        Ok(out) => (out, host_out),
        Err(why) => panic!("{why}\nthe host's stderr:\n{}", stderr(&host_out)),
    }
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn events(report: &serde_json::Value) -> Vec<(f64, String, String)> {
    report["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let what = e["what"].as_str().unwrap().to_string();
            (e["t_s"].as_f64().unwrap(), what, e["detail"].as_str().unwrap_or("").to_string())
        })
        .collect()
}

#[test]
fn the_remote_policy_drives_the_sim_as_the_local_one_does() {
    let _serial = serial();
    // Raw frames: the policy host sees exactly the pixels a local policy sees.
    let s = split("bridge-same", |t| t.replace("frames = \"jpeg\"", "frames = \"raw\""));
    let local = TestSetup::from_asset("sim-transfer-cube.toml", "bridge-local", |t| t);
    let local_report = local.file("report.json");
    let out = wait_output(
        local.spawn(&["--episodes", "1", "--report", local_report.to_str().unwrap()]),
        Duration::from_secs(120),
    );
    assert!(out.status.success(), "{}", stderr(&out));

    let host_report = s.host.file("report.json");
    let host = s.host.spawn(&["--duration", "150", "--report", host_report.to_str().unwrap()]);
    let ws_report = s.ws.file("report.json");
    let (out, host_out) = finish(
        s.ws.spawn(&["--episodes", "1", "--report", ws_report.to_str().unwrap()]),
        host,
        Duration::from_secs(150),
    );
    assert!(out.status.success(), "{}\nhost:\n{}", stderr(&out), stderr(&host_out));

    let (ws, loc, far) = (read_json(&ws_report), read_json(&local_report), read_json(&host_report));
    assert_eq!(ws["task"]["episodes"], 1);
    let link = &ws["bridges"]["to-policy-host"];
    assert_eq!(link["peer"], "to-workstation");
    assert_eq!(link["stale_dropped"], 0, "{link}");
    assert_eq!(link["rejected"], 0, "{link}");
    assert!(link["bytes_in"].as_u64().unwrap() > 0 && link["bytes_out"].as_u64().unwrap() > 0, "{link}");
    // The same observations give the same actions: the executed chunks agree bit for bit.
    assert!(ws["policy"]["executed_chunks"].as_u64().unwrap() > 0, "{}", ws["policy"]);
    assert_eq!(ws["policy"]["executed_digest"], loc["policy"]["executed_digest"], "remote {ws:#}\nlocal {loc:#}");
    let (a, b) = (&ws["task"]["results"][0], &loc["task"]["results"][0]);
    for field in ["seed", "max_reward", "success", "steps"] {
        assert_eq!(a[field], b[field], "{field}: remote {a}, local {b}");
    }
    // The host saw the world's streams, with their ages across the link.
    let frames = &far["streams"][format!("foresight/{}/camera/top/frame", s.host.name)];
    assert!(frames["messages"].as_u64().unwrap() > 100, "{frames}");
    assert!(far["policy"]["chunks"].as_u64().unwrap() > 0);
}

#[test]
fn a_lost_link_holds_the_followers_until_the_operator_resumes() {
    let _serial = serial();
    let s = split("bridge-cut", |t| t);
    // The policy host's clock reads 5 s behind: without the measured offset
    // every command it sends would look 5 s old and be dropped.
    let (host, ws, started, ws_report) =
        one_episode_with_control(&s, "9 policy\n", &[("FORESIGHT_BRIDGE_CLOCK_SKEW_NS", "-5000000000")]);
    std::thread::sleep(Duration::from_secs(5));
    let bridge = s.host.node_pid("to-workstation").expect("the host's bridge runs");
    // SAFETY: plain kill(2): the policy host's bridge dies; its launcher restarts it.
    unsafe { libc::kill(bridge, libc::SIGKILL) };
    let cut_s = started.elapsed().as_secs_f64();
    let (out, host_out) = finish(ws, host, Duration::from_secs(150));
    let r = read_json(&ws_report);
    let ev = events(&r);
    let find = |what: &str, after: f64| ev.iter().find(|(t, w, _)| w == what && *t >= after).cloned();
    let down = find("link down", 0.0).unwrap_or_else(|| panic!("no link down: {ev:?}"));
    // Launch to the launcher's clock start takes a few ms; the link is down within its timeout.
    assert!(down.0 - cut_s < 1.0, "link down at {:.2} s, cut at {cut_s:.2} s", down.0);
    let hold = find("mode hold", down.0).unwrap_or_else(|| panic!("no hold after the link went down: {ev:?}"));
    assert!(hold.2.contains("link `to-policy-host` lost"), "{hold:?}");
    assert!(hold.0 - down.0 < 0.05, "{hold:?} after {down:?}");
    let up = find("link up", down.0).unwrap_or_else(|| panic!("the link never came back: {ev:?}"));
    // Back, but still holding: the policy resumes only on the operator's word (at 9 s).
    let resumed = find("mode policy", down.0).unwrap_or_else(|| panic!("never resumed: {ev:?}"));
    assert!(resumed.0 >= 8.9 && resumed.0 > up.0, "{resumed:?} {up:?}");
    assert!(
        !ev.iter().any(|(t, w, _)| w.starts_with("mode ") && *t > hold.0 && *t < resumed.0),
        "nothing resumed by itself: {ev:?}"
    );
    // The episode finished after the resume, driven across the skewed clocks.
    assert!(out.status.success(), "{}\nhost:\n{}", stderr(&out), stderr(&host_out));
    assert_eq!(r["task"]["episodes"], 1);
    let link = &r["bridges"]["to-policy-host"];
    let offset = link["clock_offset_ms"].as_f64().unwrap();
    assert!((offset + 5000.0).abs() < 20.0, "measured offset {offset} ms, injected -5000 ms");
    assert!(link["downs"].as_u64().unwrap() >= 1);
    assert!(r["policy"]["executed_chunks"].as_u64().unwrap() > 0);
}

#[test]
fn a_wrong_access_key_is_refused_with_a_clear_line() {
    let _serial = serial();
    let s = split("bridge-key", |t| t);
    let host = s.host.spawn_env(&["--duration", "60"], &[("FORESIGHT_BRIDGE_KEY", "the-lab-key")]);
    let (out, host_out) = finish(
        s.ws.spawn_env(&["--duration", "30"], &[("FORESIGHT_BRIDGE_KEY", "a-guess")]),
        host,
        Duration::from_secs(60),
    );
    let log = stderr(&out);
    assert!(!out.status.success(), "{log}");
    assert!(
        log.contains("bridge `to-policy-host` was refused by its peer: the peer holds a different access key"),
        "{log}"
    );
    assert!(stderr(&host_out).contains("refused a ping: the peer signs with a different access key"));
    // The wrong key drove nothing: the host's policy never ran a chunk on the followers.
    assert!(!log.contains("episode succeeded"));
}

#[test]
fn a_remote_policy_that_never_commands_is_held_with_the_reason() {
    let _serial = serial();
    let s = split("bridge-mute", |t| t);
    // The host's policy runs, but no command comes back over the link.
    let host_setup = std::fs::read_to_string(&s.host.path).unwrap();
    let muted = host_setup.replace("export = [\"arm/*/command\", ", "export = [");
    assert_ne!(muted, host_setup, "the host's export list changed shape");
    std::fs::write(&s.host.path, muted).unwrap();
    let host = s.host.spawn(&["--duration", "60"]);
    let report = s.ws.file("report.json");
    let (out, host_out) =
        finish(s.ws.spawn(&["--duration", "16", "--report", report.to_str().unwrap()]), host, Duration::from_secs(90));
    let ev = events(&read_json(&report));
    let quiet = ev
        .iter()
        .find(|(_, w, _)| w == "remote policy quiet")
        .unwrap_or_else(|| panic!("{ev:?}\n{}\nhost:\n{}", stderr(&out), stderr(&host_out)));
    // The first command's timeout is 10 s from when policy mode met the link up.
    assert!(quiet.0 > 9.9 && quiet.0 < 13.0, "{quiet:?}");
    assert!(quiet.2.contains("the remote policy sent no command for 1"), "{quiet:?}");
    let hold = ev.iter().find(|(t, w, _)| w == "mode hold" && *t >= quiet.0).unwrap_or_else(|| panic!("{ev:?}"));
    assert!(hold.2.contains("link `to-policy-host` up"), "{hold:?}");
}

#[test]
fn a_remote_policy_that_hangs_is_held_with_the_reason() {
    let _serial = serial();
    let s = split("bridge-hang", |t| t);
    let (host, ws, _, ws_report) = one_episode_with_control(&s, "11 policy\n", &[]);
    std::thread::sleep(Duration::from_secs(5));
    let policy = s.host.node_pid("policy").expect("the host's policy runs");
    // SAFETY: plain kill(2): the policy stops answering, its process and the link stay.
    unsafe { libc::kill(policy, libc::SIGSTOP) };
    let stopped_ns = foresight_runtime::clock::now_ns();
    std::thread::sleep(Duration::from_secs(4));
    // SAFETY: as above.
    unsafe { libc::kill(policy, libc::SIGCONT) };
    let (out, host_out) = finish(ws, host, Duration::from_secs(150));
    assert!(out.status.success(), "{}\nhost:\n{}", stderr(&out), stderr(&host_out));
    let r = read_json(&ws_report);
    let ev = events(&r);
    let quiet = ev.iter().find(|(_, w, _)| w == "remote policy quiet").unwrap_or_else(|| panic!("{ev:?}"));
    let hold = ev.iter().find(|(t, w, _)| w == "mode hold" && *t >= quiet.0).unwrap_or_else(|| panic!("{ev:?}"));
    assert!(
        hold.2.contains("the remote policy sent no command") && hold.2.contains("link `to-policy-host` up"),
        "{hold:?}"
    );
    // Quiet for the timeout (2 s) since the last command, seen at the next
    // status (0.1 s). The stop on the report's clock (its start is after
    // the spawn); the last command may be a chunk's inference before it.
    let stopped_s = (stopped_ns - r["start_monotonic_ns"].as_u64().unwrap()) as f64 / 1e9;
    assert!(quiet.0 > stopped_s + 1.5 && quiet.0 < stopped_s + 3.0, "{quiet:?}, stopped at {stopped_s:.2} s");
    assert!(!ev.iter().any(|(_, w, _)| w == "link down"), "the link itself stayed up: {ev:?}");
    let resumed = ev.iter().find(|(t, w, _)| w == "mode policy" && *t > hold.0).unwrap_or_else(|| panic!("{ev:?}"));
    assert!(resumed.0 >= 10.9, "only the operator resumes: {resumed:?}");
    assert_eq!(r["task"]["episodes"], 1);
}
