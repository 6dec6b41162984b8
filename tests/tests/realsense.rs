//! `driver = "realsense"` end to end through pyrealsense2 itself: a
//! recording of a software RealSense, made here, plays back as the device
//! (colour and aligned depth at the recorded rate, their content as
//! recorded); a serial that is not connected is one line before anything
//! starts. No RealSense is on this machine: what a real one adds (its
//! modes, its host-clock timestamps) is not exercised here.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use foresight_e2e::*;

/// 60 frames of 64×48 at 30 fps, serial 000000000042 (see the script).
fn make_recording(path: &Path) {
    let out = Command::new(root().join(".venv/bin/python"))
        .arg(root().join("scripts/make-realsense-recording.py"))
        .arg(path)
        .output()
        .unwrap();
    assert!(out.status.success(), "making the recording: {}", String::from_utf8_lossy(&out.stderr));
}

fn realsense_setup(test: &str, fields: &str) -> TestSetup {
    TestSetup::from_asset("standin.toml", test, |t| {
        let t = t.replacen(
            "driver = \"test-pattern\"\nwidth = 640\nheight = 480\nfps = 30",
            &format!("driver = \"realsense\"\n{fields}\nwidth = 64\nheight = 48\nfps = 30"),
            1,
        );
        match fields.contains("depth = true") {
            true => t.replacen("cameras = [\"top\"]", "cameras = [\"top\", \"top_depth\"]", 1),
            false => t,
        }
    })
}

#[test]
fn a_realsense_recording_plays_as_the_camera_with_depth_aligned_to_colour() {
    let _serial = serial();
    let setup = realsense_setup("realsense-run", "source = \"rec.db3\"\ndepth = true\nlooped = true");
    make_recording(&setup.file("rec.db3"));

    let (report, rrd) = (setup.file("r.json"), setup.file("r.rrd"));
    let args = ["--duration", "4", "--report", report.to_str().unwrap(), "--rrd", rrd.to_str().unwrap()];
    let out = wait_output(setup.spawn(&args), Duration::from_secs(90));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{log}");
    assert!(log.contains("camera `top` up: Foresight test RealSense 000000000042"), "{log}");
    let r = read_json(&report);
    for stream in ["top", "top_depth"] {
        let s = &r["streams"][format!("foresight/{}/camera/{stream}/frame", setup.name)];
        let hz = s["rate_hz"].as_f64().unwrap_or(0.0);
        // The recording's 30 fps, looped past its 2 s end; as fast as it reads would be hundreds.
        assert!((24.0..36.0).contains(&hz), "{stream}: {hz} Hz: {s:#}");
    }
    let entities = rrd_entities(&rrd);
    assert!(entities.contains_key("/cameras/top") && entities.contains_key("/cameras/top_depth"), "{entities:?}");

    // Frame by frame, colour and depth are the recorded ones, of the same instant.
    let dir = setup.file("preview");
    let out = Command::new(bin())
        .args(["camera", "preview", "--setup", setup.path.to_str().unwrap(), "--camera", "top", "--frames", "4"])
        .args(["--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    for k in 0..4 {
        let rgb = image::open(dir.join(format!("top-{k}.png"))).unwrap().to_rgb8();
        assert_eq!(rgb.dimensions(), (64, 48));
        let (left, right) = (rgb.get_pixel(0, 10), rgb.get_pixel(63, 10));
        assert_eq!((left[1], right[1], left[2]), (0, 255, 100), "frame {k}: the recorded gradient and blue");
        let i = usize::from(left[0]) / 8;
        let depth = image::open(dir.join(format!("top_depth-{k}.png"))).unwrap().to_luma16();
        let mut mm: Vec<u16> = depth.pixels().map(|p| p[0]).filter(|&z| z > 0).collect();
        mm.sort();
        assert!(mm.len() > 64 * 48 / 2, "frame {k}: most pixels have depth ({} of {})", mm.len(), 64 * 48);
        assert_eq!(usize::from(mm[mm.len() / 2]), 500 + 10 * i, "frame {k}: colour says recorded frame {i}");
    }
}

#[test]
fn a_realsense_that_is_not_connected_is_one_line_before_anything_starts() {
    let setup = realsense_setup("realsense-missing", "serial = \"000000000999\"");
    let out = wait_output(setup.spawn(&["--duration", "2"]), Duration::from_secs(60));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    let last = log.lines().last().unwrap_or("");
    assert!(!out.status.success(), "{log}");
    assert!(
        last.starts_with("error: ")
            && last.contains("camera `top`: no RealSense with serial 000000000999 is connected (connected: none"),
        "{log}"
    );
    assert!(setup.processes().is_empty(), "nothing started: {:?}", setup.processes());

    let both = realsense_setup("realsense-both", "serial = \"1\"\nsource = \"rec.db3\"");
    let out = wait_output(both.spawn(&["--duration", "2"]), Duration::from_secs(30));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(log.contains("a realsense camera needs `serial`") && log.contains("not both"), "{log}");
    assert!(log.contains("setup.toml:8:"), "names the camera's line: {log}");

    let gone = realsense_setup("realsense-gone", "source = \"nowhere.db3\"");
    let out = wait_output(gone.spawn(&["--duration", "2"]), Duration::from_secs(30));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(log.contains("camera `top`: recording `") && log.contains("nowhere.db3` is not a file"), "{log}");

    // `camera list` asks pyrealsense2 too: none connected here, and it says so.
    let out = Command::new(bin()).args(["camera", "list", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let listed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(listed["realsense"], serde_json::json!([]), "{listed:#}");
    let problems = listed["problems"].as_array().unwrap();
    assert!(
        !problems.iter().any(|p| p.as_str().unwrap_or("").contains("RealSense")),
        "pyrealsense2 loads: {problems:?}"
    );
}
