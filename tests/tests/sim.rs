//! End-to-end: the simulated ALOHA world with its scripted operator, through
//! the real processes and the normal teleop path.

use std::time::Duration;

use foresight_e2e::*;

fn small_camera(t: String) -> String {
    t.replace("width = 640, height = 480", "width = 128, height = 96")
}

/// The setup without its `[policy]` table (the last one), for runs without
/// the camera the policy needs.
fn without_policy(t: String) -> String {
    match t.find("\n[policy]") {
        Some(i) => t[..=i].to_string(),
        None => t,
    }
}

/// The default setup in teleop: the scripted operator drives.
fn teleop(t: String) -> String {
    small_camera(t).replace("start = true", "start = false")
}

/// The default run as `scripts/run.sh` starts it, one episode long: the
/// shipped policy drives both followers from the first step, and the report
/// and the `.rrd` carry what the window shows of it.
#[test]
fn the_default_run_is_the_shipped_policy_driving() {
    shipped_policy_drives("sim-transfer-cube.toml", "sim-default", "sim-cube");
}

/// The insertion setup runs its own shipped policy the same way.
#[test]
fn the_insertion_setup_is_its_shipped_policy_driving() {
    shipped_policy_drives("sim-insertion.toml", "sim-insertion-policy", "sim-insertion");
}

/// One episode of `asset` as shipped: policy `policy` (under assets/policy)
/// executes whole chunks from the first step, imagines, and has its
/// imagination scored; the `.rrd` carries the paths and the frames.
fn shipped_policy_drives(asset: &str, test: &str, policy: &str) {
    let _serial = serial();
    let setup = TestSetup::from_asset(asset, test, |t| t);
    let (report, rrd) = (setup.file("r.json"), setup.file("r.rrd"));
    let child = setup.spawn(&["--episodes", "1", "--report", report.to_str().unwrap(), "--rrd", rrd.to_str().unwrap()]);
    let out = wait_output(child, Duration::from_secs(300));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    let r = read_json(&report);
    assert_eq!(mode_events(&r).first().map(String::as_str), Some("mode policy"), "{:#}", r["events"]);
    assert_eq!(r["task"]["results"][0]["steps"], 401, "{:#}", r["task"]);
    // Whole chunks, executed open loop over the episode's 400 commanded steps.
    let p = &r["policy"];
    let chunk = read_json(&root().join("assets/policy").join(policy).join("config.json"))["chunk"].as_u64().unwrap();
    assert!(p["executed_chunks"].as_u64().unwrap() >= 400 / chunk, "{p:#}");
    assert!(p["imagined"].as_u64().unwrap() >= 2, "{p:#}");
    let im = &r["imagination"];
    assert!(im["scored"].as_u64().unwrap() >= 1, "{im:#}");
    let h0 = &im["horizon"][0];
    assert!(h0["imagined_db"].as_f64().unwrap() > 10.0 && h0["floor_db"].as_f64().unwrap() > 10.0, "{im:#}");
    let entities = rrd_entities(&rrd);
    for e in ["policy/ee_path/left", "policy/ee_path/right", "policy/imagined_frame", "policy/real_frame"] {
        assert!(entities.keys().any(|k| k.ends_with(e)), "{e}: {entities:?}");
    }
    assert!(entities.keys().any(|k| k.contains("policy/imagination_psnr/imagined")), "{entities:?}");
}

#[test]
fn a_scripted_transfer_succeeds_through_teleop() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube.toml", "sim-cube", teleop);
    let (report, rrd) = (setup.file("r.json"), setup.file("r.rrd"));
    let child = setup.spawn(&["--episodes", "1", "--report", report.to_str().unwrap(), "--rrd", rrd.to_str().unwrap()]);
    let out = wait_output(child, Duration::from_secs(240));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{r:#}");
    assert_eq!(r["task"]["name"], "transfer-cube");
    assert_eq!(r["task"]["episodes"], 1);
    assert_eq!(r["task"]["successes"], 1, "{:#}", r["task"]);
    assert_eq!(r["task"]["results"][0]["seed"], 0);
    assert_eq!(r["task"]["results"][0]["max_reward"], 4);
    let frames = &r["streams"][format!("foresight/{}/camera/top/frame", setup.name)];
    assert!(frames["messages"].as_u64().unwrap() > 400, "one frame per step: {frames:#}");
    assert_eq!(frames["publisher"], "sim");
    // Each follower carries 7 joints (6 + gripper): 14-D in all.
    let entities = rrd_entities(&rrd);
    for arm in ["left", "right", "leader-left", "leader-right"] {
        assert!(entities.keys().any(|k| k.ends_with(&format!("arms/{arm}/q6"))), "{arm}: {entities:?}");
        assert!(!entities.keys().any(|k| k.ends_with(&format!("arms/{arm}/q7"))), "{arm}: {entities:?}");
    }
    assert!(entities.keys().any(|k| k.ends_with("cameras/top")));
    // The default setup's policy rides along in teleop: its chunks (not
    // executed), their end-effector paths, the imagined frames, and once
    // their future has happened the real ones and the scores.
    let p = &r["policy"];
    assert!(p["chunks"].as_u64().unwrap() >= 2 && p["executed_chunks"] == 0, "{p:#}");
    assert!(p["imagined"].as_u64().unwrap() >= 2, "{p:#}");
    let im = &r["imagination"];
    assert!(im["scored"].as_u64().unwrap() >= 1, "{im:#}");
    let h0 = &im["horizon"][0];
    assert!(h0["count"].as_u64().unwrap() >= 1 && h0["imagined_db"].as_f64().unwrap() > 5.0, "{im:#}");
    assert!(h0["ceiling_db"].as_f64().is_some() && h0["floor_db"].as_f64().unwrap() > 5.0, "{im:#}");
    for e in ["policy/ee_path/left", "policy/ee_path/right", "policy/imagined_frame", "policy/real_frame"] {
        assert!(entities.keys().any(|k| k.ends_with(e)), "{e}: {entities:?}");
    }
    assert!(entities.keys().any(|k| k.contains("policy/imagination_psnr/imagined")), "{entities:?}");
}

#[test]
fn a_scripted_insertion_succeeds_through_teleop() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-insertion.toml", "sim-insertion", |t| {
        // No pictures needed here (rendering is the sim's main cost), so no
        // policy either, which needs them.
        without_policy(t)
            .replace("camera = { name = \"top\", width = 640, height = 480, shadows = false, every = 1 }\n", "")
    });
    let report = setup.file("r.json");
    let out =
        wait_output(setup.spawn(&["--episodes", "1", "--report", report.to_str().unwrap()]), Duration::from_secs(240));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = read_json(&report);
    assert_eq!(r["task"]["successes"], 1, "{:#}", r["task"]);
    assert!(r["task"]["results"][0]["realtime_factor"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_missing_python_package_says_how_to_install_it() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube.toml", "sim-nopy", teleop);
    let report = setup.file("r.json");
    let child = setup
        .spawn_env(&["--episodes", "1", "--report", report.to_str().unwrap()], &[("FORESIGHT_VENV", "/nonexistent")]);
    let out = wait_output(child, Duration::from_secs(60));
    assert_eq!(out.status.code(), Some(1));
    let r = read_json(&report);
    let failure = r["failures"][0].as_str().unwrap();
    assert!(failure.contains("during start-up") && failure.contains("No module named"), "{failure}");
    assert!(failure.contains("scripts/bootstrap.sh"), "{failure}");
    assert!(eventually(Duration::from_secs(3), || setup.processes().is_empty()));
}

#[test]
fn realtime_paces_the_sim_to_the_wall_clock() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube.toml", "sim-realtime", |t| {
        without_policy(t)
            .replace("realtime = false", "realtime = true")
            .replace("camera = { name = \"top\", width = 640, height = 480, shadows = false, every = 1 }\n", "")
    });
    let report = setup.file("r.json");
    let out =
        wait_output(setup.spawn(&["--episodes", "1", "--report", report.to_str().unwrap()]), Duration::from_secs(120));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = read_json(&report);
    let episode = &r["task"]["results"][0];
    assert_eq!(episode["success"], true, "{episode:#}");
    // 401 steps of 20 ms: about 8 s, whatever the CPU could do.
    let rtf = episode["realtime_factor"].as_f64().unwrap();
    assert!((0.85..=1.02).contains(&rtf), "real-time factor {rtf}");
    assert!(episode["seconds"].as_f64().unwrap() >= 8.0, "{episode:#}");
}

#[test]
fn recording_the_sim_makes_one_episode_per_demonstration_on_the_sim_clock() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube.toml", "sim-record", teleop);
    let (dir, report) = (setup.file("dataset"), setup.file("r.json"));
    let args = [
        "--record",
        dir.to_str().unwrap(),
        "--episodes",
        "1",
        "--duration",
        "200",
        "--report",
        report.to_str().unwrap(),
    ];
    let out = wait_output(setup.spawn(&args), Duration::from_secs(240));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{log}");
    assert!(log.contains("frames it missed per camera: top 0"), "{log}");
    assert!(log.contains("sim steps recorded without their own frame: 0"), "{log}");
    let r = read_json(&report);
    assert_eq!(r["recording"]["episodes_saved"], 1, "{:#}", r["recording"]);
    let out =
        std::process::Command::new(bin()).args(["dataset", "info", dir.to_str().unwrap(), "--json"]).output().unwrap();
    let i: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((i["episodes"].as_u64(), i["fps"].as_u64()), (Some(1), Some(50)));
    let e = &i["per_episode"][0];
    // The scripted demonstration's 401 steps, each exactly one 20 ms period of sim time.
    assert_eq!(e["frames"], 401, "{e:#}");
    assert_eq!(e["off_period_frames"], 0, "{e:#}");
    // The scene's seed travels with the episode, so eval can refuse a policy's own demonstrations.
    assert_eq!(e["sim_seed"], r["task"]["results"][0]["seed"], "{e:#}");
    assert!(e["sim_seed"].is_u64(), "{e:#}");
    assert!(e["max_period_error_ms"].as_f64().unwrap() < 0.01, "{e:#}");
    assert_eq!(i["tasks"][0], "pick up the cube with the right arm and hand it to the left arm");
    let state = &i["features"];
    assert!(state.as_array().unwrap().iter().any(|f| f == "observation.images.top"), "{state}");
    // Each row is its own step: the scripted trajectory moves every step, so
    // no state or action repeats the row before (reading the bus in batches
    // once gave a batch's rows the newest state and action).
    let rows = foresight_data::v3::Dataset::open(&dir).unwrap().rows(0).unwrap();
    let repeats = |v: &[f32]| v.chunks(14).zip(v.chunks(14).skip(1)).filter(|(a, b)| a == b).count();
    assert_eq!(repeats(&rows.state), 0, "repeated states");
    assert!(repeats(&rows.action) <= 2, "repeated actions: {}", repeats(&rows.action));
    // Joints named and the robot typed as ALOHA's own datasets are, for LeRobot's tools.
    let info = read_json(&dir.join("meta/info.json"));
    assert_eq!(info["robot_type"], "aloha");
    let names = &info["features"]["observation.state"]["names"];
    assert_eq!(names[0], "left_waist", "{names}");
    assert_eq!(names[6], "left_gripper", "{names}");
    assert_eq!(names[13], "right_gripper", "{names}");
    assert_eq!(info["features"]["action"]["names"], *names);
    let verify = std::process::Command::new(bin()).args(["dataset", "verify", dir.to_str().unwrap()]).status().unwrap();
    assert!(verify.success());
}
