//! Recording demonstrations through the real binary: episodes that read
//! back and verify, operator commands, and SIGKILLs at random moments.

use std::process::Command;
use std::time::Duration;

use foresight_e2e::*;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn recording_setup(test: &str, recorder: &str) -> TestSetup {
    TestSetup::from_asset("standin.toml", test, |t| format!("{t}\n[recorder]\n{recorder}\n"))
}

fn dataset(args: &[&str]) -> std::process::Output {
    Command::new(bin()).arg("dataset").args(args).output().unwrap()
}

fn info(dir: &std::path::Path) -> serde_json::Value {
    let out = dataset(&["info", dir.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn recorded_episodes_read_back_and_verify() {
    let _serial = serial();
    let setup = recording_setup("record", "episode_s = 2.0\nreset_s = 0.5\ntask = \"wave at the camera\"");
    let (dir, report) = (setup.file("dataset"), setup.file("r.json"));
    let args = [
        "--duration",
        "30",
        "--record",
        dir.to_str().unwrap(),
        "--episodes",
        "2",
        "--report",
        report.to_str().unwrap(),
    ];
    let out = wait_output(setup.spawn(&args), Duration::from_secs(60));
    assert!(out.status.success(), "{}", stderr(&out));
    let r = read_json(&report);
    assert!(r["duration_s"].as_f64().unwrap() < 15.0, "stops once 2 episodes are saved: {}", r["duration_s"]);
    assert_eq!(r["recording"]["episodes_saved"], 2, "{:#}", r["recording"]);
    assert_eq!(r["recording"]["state"], "done");
    assert!(r["recording"]["last_save_s"].as_f64().unwrap() < 1.0, "saving took {}", r["recording"]["last_save_s"]);

    let i = info(&dir);
    assert_eq!((i["episodes"].as_u64(), i["fps"].as_u64()), (Some(2), Some(30)));
    assert_eq!(i["tasks"], serde_json::json!(["wave at the camera"]));
    for e in i["per_episode"].as_array().unwrap() {
        let n = e["frames"].as_u64().unwrap();
        assert!((55..=62).contains(&n), "2 s at 30 fps: {e:#}");
        // Late frames are counted, not forbidden: how late depends on the load
        // (the suite's other runs share the cores); `bench record` measures it.
        let late_ms = e["max_period_error_ms"].as_f64().unwrap();
        let off = e["off_period_frames"].as_u64().unwrap();
        assert!(late_ms < 1000.0 / 30.0 * 0.2 || off >= 1, "a frame {late_ms} ms off its period is counted: {e:#}");
        assert!(late_ms < 500.0 && off < n / 2, "{e:#}");
    }
    let out = dataset(&["verify", dir.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((v["ok"].as_bool(), v["frames"].as_u64()), (Some(true), i["frames"].as_u64()));

    // Any episode exports to rerun.
    let rrd = setup.file("ep0.rrd");
    let out = dataset(&["rrd", dir.to_str().unwrap(), "--episode", "0", "--out", rrd.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let entities = rrd_entities(&rrd);
    let frames = i["per_episode"][0]["frames"].as_u64().unwrap() as usize;
    let rows = |e: &str| entities.iter().filter(|(k, _)| k.ends_with(e)).map(|(_, n)| *n).sum::<usize>();
    assert_eq!(rows("cameras/top"), frames, "{entities:?}");
    assert_eq!(rows("arms/state/q0"), frames, "{entities:?}");
    assert_eq!(rows("arms/action/q13"), frames, "{entities:?}");

    // A second run appends to the same dataset.
    let out = wait_output(
        setup.spawn(&["--duration", "30", "--record", dir.to_str().unwrap(), "--episodes", "1"]),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(info(&dir)["episodes"], 3);
}

#[test]
fn next_rerecord_and_stop_come_from_the_control_script() {
    let _serial = serial();
    let setup = recording_setup("record-control", "episode_s = 60.0\nreset_s = 0.5");
    let (dir, report, control) = (setup.file("dataset"), setup.file("r.json"), setup.file("control.txt"));
    std::fs::write(
        &control,
        "1 task pick up the red block\n2 next\n3 task stack it on the blue one\n4 rerecord\n6 stop-recording\n",
    )
    .unwrap();
    let args = [
        "--duration",
        "30",
        "--record",
        dir.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--control",
        control.to_str().unwrap(),
    ];
    let out = wait_output(setup.spawn(&args), Duration::from_secs(60));
    assert!(out.status.success(), "{}", stderr(&out));
    let r = read_json(&report);
    assert_eq!(r["recording"]["episodes_saved"], 2, "{:#}", r["events"]);
    let commands: Vec<_> = r["events"].as_array().unwrap().iter().filter(|e| e["what"] == "recorder command").collect();
    assert_eq!(commands.len(), 5, "{:#}", r["events"]);
    let i = info(&dir);
    assert_eq!(i["episodes"], 2);
    // The first episode began before the first task command; the re-recorded
    // second one after the second.
    assert_eq!(i["per_episode"][0]["tasks"], serde_json::json!(["teleoperated demonstration"]));
    assert_eq!(i["per_episode"][1]["tasks"], serde_json::json!(["stack it on the blue one"]));
    // The re-recorded episode started after the rerecord at 4 s and ended at 6 s.
    let second = i["per_episode"][1]["seconds"].as_f64().unwrap();
    assert!(second < 2.5, "the discarded take is not in it: {second} s");
    assert!(dataset(&["verify", dir.to_str().unwrap()]).status.success());
}

#[test]
fn a_sigkilled_recorder_comes_back_and_loses_at_most_the_episode_in_progress() {
    let _serial = serial();
    for (seed, kill_at_ms) in [(1u32, 1900u64), (2, 2650), (3, 3400)] {
        let setup = recording_setup(&format!("record-kill-{seed}"), "episode_s = 1.0\nreset_s = 0.2");
        let (dir, report) = (setup.file("dataset"), setup.file("r.json"));
        let args = ["--duration", "8", "--record", dir.to_str().unwrap(), "--report", report.to_str().unwrap()];
        let child = setup.spawn(&args);
        std::thread::sleep(Duration::from_millis(kill_at_ms));
        let pid = setup.node_pid("recorder").expect("the recorder runs");
        // SAFETY: plain kill(2) of the test's own node process.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        let out = wait_output(child, Duration::from_secs(60));
        let r = read_json(&report);
        assert!(out.status.success(), "seed {seed}: {}\n{:#}", stderr(&out), r["failures"]);
        assert_eq!(r["nodes"]["recorder"]["restarts"], 1, "seed {seed}: {:#}", r["nodes"]["recorder"]);
        let events = r["events"].as_array().unwrap();
        let count = |what: &str| events.iter().filter(|e| e["what"] == what).count();
        let (saved, lost) = (count("episode saved"), count("episode lost"));
        assert!(lost <= 1 && r["recording"]["episodes_lost"] == lost, "seed {seed}: {:#}", r["recording"]);
        // The restarted recorder went on: episodes after the kill were saved.
        let t = |e: &serde_json::Value| e["t_s"].as_f64().unwrap();
        let killed_at = t(events.iter().find(|e| e["what"] == "node down").expect("the kill was seen"));
        let after = events.iter().filter(|e| e["what"] == "episode saved" && t(e) > killed_at + 1.0).count();
        assert!(after >= 1, "seed {seed}: nothing saved after the restart: {events:#?}");
        // What the report counts is on disk, and the dataset is whole without repair.
        let on_disk = info(&dir)["episodes"].as_u64().unwrap();
        assert_eq!(r["recording"]["episodes_saved"], on_disk, "seed {seed}");
        assert!(on_disk as usize >= saved, "seed {seed}: {on_disk} on disk, {saved} saved events");
        assert!(dataset(&["verify", dir.to_str().unwrap()]).status.success(), "seed {seed}");
    }
}

#[test]
fn stop_recording_during_the_reset_ends_the_recording() {
    let _serial = serial();
    // Episode 0 ends at 3 s (`next`); the 3 s reset ends at about 6 s, where
    // `stop-recording` lands just before, at or just after it.
    for (k, stop_at) in ["5.8", "6.0", "6.2"].into_iter().enumerate() {
        let setup = recording_setup(&format!("record-stop-{k}"), "episode_s = 20.0\nreset_s = 3.0");
        let (dir, report, control) = (setup.file("dataset"), setup.file("r.json"), setup.file("control.txt"));
        std::fs::write(&control, format!("3 next\n{stop_at} stop-recording\n")).unwrap();
        let args = [
            &["--duration", "12", "--record", dir.to_str().unwrap(), "--episodes", "2"][..],
            &["--report", report.to_str().unwrap(), "--control", control.to_str().unwrap()],
        ]
        .concat();
        let out = wait_output(setup.spawn(&args), Duration::from_secs(60));
        let r = read_json(&report);
        assert!(out.status.success(), "stop at {stop_at}: {}\n{:#}", stderr(&out), r["failures"]);
        let on_disk = info(&dir)["episodes"].as_u64().unwrap();
        assert_eq!(r["recording"]["episodes_saved"], on_disk, "stop at {stop_at}: {:#}", r["recording"]);
        // Episode 0 is saved. Episode 1 is never begun (stop during the
        // reset), discarded if it had no frame yet, or, begun just before
        // the stop, saved short: never an empty episode, never a failure.
        let i = info(&dir);
        assert!((1..=2).contains(&on_disk), "stop at {stop_at}: {:#}", r["events"]);
        if on_disk == 2 {
            let second = i["per_episode"][1]["seconds"].as_f64().unwrap();
            assert!(second > 0.0 && second < 1.0, "stop at {stop_at}: episode 1 is {second} s");
        }
        assert!(dataset(&["verify", dir.to_str().unwrap()]).status.success(), "stop at {stop_at}");
    }
}

#[test]
fn act_hdf5_episodes_convert_from_the_command_line() {
    use foresight_data::{CameraFrames, Episode};
    let dir = scratch("convert");
    std::fs::create_dir_all(dir.join("act")).unwrap();
    for k in 0..2 {
        let n = 15;
        let e = Episode {
            index: k,
            task: String::new(),
            fps: 50,
            timestamps: vec![],
            states: (0..n).map(|i| vec![i as f32; 14]).collect(),
            actions: (0..n).map(|i| vec![-(i as f32); 14]).collect(),
            images: vec![CameraFrames {
                camera: "top".into(),
                width: 32,
                height: 24,
                frames: vec![vec![90u8; 32 * 24 * 3]; n],
            }],
            sim_seed: None,
        };
        foresight_data::hdf5::write_act_episode(&dir.join(format!("act/episode_{k}.hdf5")), &e).unwrap();
    }
    let v3 = dir.join("v3");
    let out = dataset(&[
        "convert",
        "--from",
        dir.join("act").to_str().unwrap(),
        "--to",
        v3.to_str().unwrap(),
        "--task",
        "transfer",
    ]);
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), stderr(&out));
    let i = info(&v3);
    assert_eq!((i["episodes"].as_u64(), i["frames"].as_u64(), i["fps"].as_u64()), (Some(2), Some(30), Some(50)));
    assert_eq!(i["tasks"], serde_json::json!(["transfer"]));
    assert!(dataset(&["verify", v3.to_str().unwrap()]).status.success());
}

/// A full disk (a 256 KiB tmpfs in a private mount namespace): reported,
/// the episode in progress dropped, the saved ones intact and verified.
#[test]
fn a_full_disk_drops_the_episode_in_progress_and_keeps_the_dataset_consistent() {
    let _serial = serial();
    let setup = recording_setup("record-full", "episode_s = 1.5\nreset_s = 0.2");
    let (mnt, out) = (setup.file("mnt"), setup.file("out"));
    std::fs::create_dir_all(&mnt).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    let script = r#"mount -t tmpfs -o size=256k tmpfs "$1" || exit 99
"$2" run --setup "$3" --headless --duration 30 --record "$1/ds" --report "$4/r.json" 2> "$4/run.log"
echo $? > "$4/rc"
"$2" dataset verify "$1/ds" --json > "$4/verify.json"
"$2" dataset info "$1/ds" --json > "$4/info.json""#;
    let status = Command::new("unshare")
        .args(["--mount", "--map-root-user", "sh", "-c", script, "sh"])
        .args([mnt.to_str().unwrap(), bin().to_str().unwrap(), setup.path.to_str().unwrap(), out.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(status.success(), "could not mount a tmpfs in a private namespace ({status})");
    let rc: i32 = std::fs::read_to_string(out.join("rc")).unwrap().trim().parse().unwrap();
    let log = std::fs::read_to_string(out.join("run.log")).unwrap();
    assert_eq!(rc, 1, "a failed recording fails the run\n{log}");
    assert!(log.contains("No space left on device"), "the cause is reported: {log}");
    let r = read_json(&out.join("r.json"));
    assert!(r["failures"].to_string().contains("recording failed"), "{:#}", r["failures"]);
    let saved = r["events"].as_array().unwrap().iter().filter(|e| e["what"] == "episode saved").count();
    assert!(saved >= 1, "some episodes fit: {:#}", r["events"]);
    let verify = read_json(&out.join("verify.json"));
    assert_eq!(verify["ok"], true, "{verify:#}");
    let info = read_json(&out.join("info.json"));
    assert_eq!(info["episodes"].as_u64().unwrap() as usize, saved, "{info:#}");
}

/// A dataset's rows are the followers' state and action: a setup with
/// cameras only cannot be recorded, and says so before anything starts
/// (it used to run, then lose the episode at the save).
#[test]
fn recording_a_setup_without_arms_is_refused_at_once() {
    let setup = TestSetup::from_asset("standin.toml", "record-no-arms", |t| {
        t.split("# Joint order").next().expect("the stand-in setup").to_string()
    });
    let data = setup.file("data");
    let out =
        wait_output(setup.spawn(&["--duration", "3", "--record", data.to_str().unwrap()]), Duration::from_secs(30));
    let log = stderr(&out);
    assert!(!out.status.success(), "{log}");
    assert!(
        log.contains("has no follower arms; a LeRobot dataset's rows are the followers' state and action"),
        "{log}"
    );
    assert!(setup.processes().is_empty(), "nothing started: {:?}", setup.processes());
}
