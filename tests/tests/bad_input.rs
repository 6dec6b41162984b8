//! Bad input: a clear one-line error that says what to change, exit code 2,
//! and nothing left running.

use std::process::Command;
use std::time::Duration;

use foresight_e2e::*;

fn run_setup(setup: &TestSetup) -> (Option<i32>, String) {
    let out = wait_output(setup.spawn(&["--duration", "2"]), Duration::from_secs(30));
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn assert_one_line_error(code: Option<i32>, log: &str, needle: &str) {
    assert_eq!(code, Some(2), "{log}");
    let last = log.lines().last().unwrap_or("");
    assert!(last.starts_with("error: ") && last.contains(needle), "{log}");
}

#[test]
fn a_mistyped_field() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "typo", |t| t.replace("fps = 30", "fsp = 30"));
    let (code, log) = run_setup(&setup);
    assert_one_line_error(code, &log, "unknown field `fsp`");
    assert!(log.contains(&format!("{}:", setup.path.display())), "names the file: {log}");
    assert!(setup.processes().is_empty());
}

#[test]
fn an_unknown_node_kind() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "kind", |t| t + "\n[[lidar]]\nname = \"l\"\n");
    let (code, log) = run_setup(&setup);
    assert_one_line_error(code, &log, "unknown field `lidar`");
    let out =
        Command::new(bin()).args(["node", "lidar", "--setup"]).arg(&setup.path).args(["--name", "x"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("'lidar'") && err.contains("possible values: arm, leader, camera"), "{err}");
}

#[test]
fn a_camera_that_does_not_exist() {
    let _serial = serial();
    let setup =
        TestSetup::from_asset("standin.toml", "nocam", |t| t.replace("cameras = [\"top\"]", "cameras = [\"wrist\"]"));
    let (code, log) = run_setup(&setup);
    assert_one_line_error(
        code,
        &log,
        "rrd.cameras names camera `wrist`, which the setup does not define (defined: top)",
    );
    assert!(setup.processes().is_empty());
}

#[test]
fn a_missing_setup_file() {
    let out = Command::new(bin()).args(["run", "--headless", "--setup", "/nonexistent/x.toml"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/x.toml: cannot read the setup file"), "{err}");
}

#[test]
fn shared_memory_too_small() {
    let _serial = serial();
    // Enough 8K cameras that their queues cannot fit in this machine's /dev/shm.
    let free = {
        let c = std::ffi::CString::new("/dev/shm").unwrap();
        let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
        assert_eq!(unsafe { libc::statvfs(c.as_ptr(), &mut st) }, 0);
        st.f_bavail as u64 * st.f_frsize as u64
    };
    let per_camera = foresight_runtime::bus::Qos::FRAMES.publisher_bytes(8192 * 8192 * 3);
    let n = free / per_camera + 1;
    let setup = TestSetup::from_asset("standin.toml", "shm", |mut t| {
        for i in 0..n {
            t += &format!("\n[[camera]]\nname = \"big{i}\"\ndriver = \"test-pattern\"\nwidth = 8192\nheight = 8192\n");
        }
        t
    });
    let (code, log) = run_setup(&setup);
    assert_one_line_error(code, &log, "shared memory too small");
    assert!(log.contains("/dev/shm"), "{log}");
    assert!(setup.processes().is_empty(), "nothing half-started: {:?}", setup.processes());
    assert!(setup.shm_files().is_empty());
}

#[test]
fn eval_needs_a_sim_and_a_policy_and_an_execution_that_makes_sense() {
    let eval = |args: &[&str]| {
        let out = Command::new(bin()).arg("eval").args(args).output().unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let policy = root().join("assets/policy/sim-tiny");
    let standin = root().join("assets/setups/standin.toml");
    let (code, log) = eval(&["--setup", standin.to_str().unwrap(), "--policy", policy.to_str().unwrap()]);
    assert_one_line_error(code, &log, "eval needs a simulated setup ([sim]); this one has none");
    let sim = root().join("assets/setups/sim-transfer-cube.toml");
    let (code, log) = eval(&["--setup", sim.to_str().unwrap(), "--policy", "/nonexistent/ckpt"]);
    assert_eq!(code, Some(2), "{log}");
    assert!(log.contains("/nonexistent/ckpt") && log.contains("config.json"), "names the checkpoint: {log}");
    let (code, log) =
        eval(&["--setup", sim.to_str().unwrap(), "--policy", policy.to_str().unwrap(), "--execute-actions", "0"]);
    assert_one_line_error(code, &log, "--execute-actions 0: each chunk must run at least one action");

    // A policy is never scored on the scenes it was trained on.
    let seen = scratch("eval-seen-seeds");
    std::fs::create_dir_all(&seen).unwrap();
    for f in ["config.json", "model.safetensors", "stats.json"] {
        std::fs::copy(policy.join(f), seen.join(f)).unwrap();
    }
    let data = r#"{"dataset": "demos", "episodes": 3, "sim_seeds": [0, 7, 100003]}"#;
    std::fs::write(seen.join("training_data.json"), data).unwrap();
    let (code, log) = eval(&["--setup", sim.to_str().unwrap(), "--policy", seen.to_str().unwrap(), "--episodes", "5"]);
    assert_one_line_error(code, &log, "seeds 100003 of this evaluation were in its training data (demos)");
    assert!(log.contains("pick --seed above 100003"), "{log}");
}
