//! The real app with its window, under Xvfb (wgpu on Mesa's llvmpipe): it
//! renders, the camera panel follows the camera, `--screenshot` saves what
//! was on screen, an e-stop typed on stdin still works with the window up,
//! and the run ends cleanly.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use foresight_e2e::*;

/// An X server of the test's own, killed when dropped.
struct Xvfb {
    child: Child,
    display: String,
}

impl Xvfb {
    fn start() -> Xvfb {
        let n = 90 + std::process::id() % 400;
        let display = format!(":{n}");
        let child = Command::new("Xvfb")
            .args([display.as_str(), "-screen", "0", "1440x900x24", "-nolisten", "tcp"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("Xvfb is needed for the window's tests (Debian package xvfb; scripts/bootstrap.sh installs it)");
        let socket = format!("/tmp/.X11-unix/X{n}");
        let start = Instant::now();
        while !Path::new(&socket).exists() {
            assert!(start.elapsed() < Duration::from_secs(10), "Xvfb {display} did not start");
            std::thread::sleep(Duration::from_millis(50));
        }
        Xvfb { child, display }
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn windowed_run(setup: &TestSetup, x: &Xvfb, args: &[&str], stdin: Stdio) -> Child {
    Command::new(bin())
        .env("DISPLAY", &x.display)
        .env_remove("WAYLAND_DISPLAY")
        .args(["run", "--setup"])
        .arg(&setup.path)
        .args(args)
        .stdin(stdin)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The middle of the central (camera) panel.
fn camera_crop(img: &image::RgbaImage) -> Vec<u8> {
    let (w, h) = img.dimensions();
    let mut out = Vec::new();
    for y in h * 15 / 100..h * 40 / 100 {
        for x in w * 30 / 100..w * 70 / 100 {
            out.extend_from_slice(&img.get_pixel(x, y).0[..3]);
        }
    }
    out
}

fn distinct_colours(img: &image::RgbaImage) -> usize {
    let mut seen: Vec<u32> = img.pixels().map(|p| u32::from_be_bytes([0, p[0], p[1], p[2]])).collect();
    seen.sort_unstable();
    seen.dedup();
    seen.len()
}

#[test]
fn the_window_renders_the_run_and_saves_a_screenshot() {
    let _serial = serial();
    let x = Xvfb::start();
    let setup = TestSetup::from_asset("standin.toml", "window", |t| t);
    let mut shots = Vec::new();
    for (i, secs) in ["5", "7"].iter().enumerate() {
        let (report, shot) = (setup.file(&format!("r{i}.json")), setup.file(&format!("shot{i}.png")));
        let args = ["--duration", secs, "--report", report.to_str().unwrap(), "--screenshot", shot.to_str().unwrap()];
        let out = wait_output(windowed_run(&setup, &x, &args, Stdio::null()), Duration::from_secs(90));
        let log = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "exit {:?}\n{log}", out.status);
        let r = read_json(&report);
        assert_eq!(r["ok"], true, "{r:#}");
        let w = &r["window"];
        assert!(w["frames"].as_u64().unwrap() >= 20, "the window kept drawing: {w:#}");
        assert!(w["frame_ms_p50"].as_f64().unwrap() > 0.0, "{w:#}");
        assert!(w["camera_frames"]["top"].as_u64().unwrap() >= 10, "the camera panel got frames: {w:#}");
        assert_eq!(w["screenshot"], shot.to_str().unwrap());
        let img = image::open(&shot).expect("the screenshot is a PNG").to_rgba8();
        assert!(img.width() >= 800 && img.height() >= 600, "{}x{}", img.width(), img.height());
        assert!(distinct_colours(&img) > 200, "not blank: {} colours", distinct_colours(&img));
        shots.push(img);
    }
    // The scrolling pattern and its frame number moved between the two ends.
    let (a, b) = (camera_crop(&shots[0]), camera_crop(&shots[1]));
    let changed = a.chunks(3).zip(b.chunks(3)).filter(|(p, q)| p != q).count();
    assert!(changed > a.len() / 3 / 20, "only {changed} camera pixels changed");
}

#[test]
fn stdin_estop_works_with_the_window_up() {
    let _serial = serial();
    let x = Xvfb::start();
    let setup = TestSetup::from_asset("standin.toml", "window-estop", |t| t);
    let report = setup.file("r.json");
    let args = ["--duration", "6", "--report", report.to_str().unwrap(), "--control", "-"];
    let mut child = windowed_run(&setup, &x, &args, Stdio::piped());
    std::thread::sleep(Duration::from_secs(3));
    use std::io::Write;
    child.stdin.as_mut().unwrap().write_all(b"estop\n").unwrap();
    let out = wait_output(child, Duration::from_secs(60));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = read_json(&report);
    let events: Vec<String> =
        r["events"].as_array().unwrap().iter().map(|e| e["what"].as_str().unwrap().to_string()).collect();
    assert!(events.iter().any(|e| e == "mode estop"), "{events:?}");
    assert!(r["window"]["frames"].as_u64().unwrap() > 0);
}
