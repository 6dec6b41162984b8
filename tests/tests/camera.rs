//! The `video` camera end to end: a clip made here plays as a live camera
//! at its own rate, loops, and records into a dataset whose video matches
//! it within the codecs' error; a missing source is one clear line.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use foresight_data::EpisodeSource;
use foresight_e2e::*;

const FRAMES: usize = 40;

/// A 2 s, 20 fps, 160×120 clip; frame i has red = 6·i, so each frame is told apart.
fn make_clip(path: &Path) {
    let script = format!(
        r#"
import av, numpy as np
c = av.open("{}", "w"); s = c.add_stream("libx264", rate=20); s.width = 160; s.height = 120; s.pix_fmt = "yuv420p"
s.options = {{"crf": "10"}}
for i in range({FRAMES}):
    img = np.zeros((120, 160, 3), np.uint8); img[:, :, 0] = 6 * i; img[:, :80, 1] = 200
    for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")): c.mux(p)
for p in s.encode(): c.mux(p)
c.close()
"#,
        path.display()
    );
    let out = Command::new(root().join(".venv/bin/python")).args(["-c", &script]).output().unwrap();
    assert!(out.status.success(), "making the clip: {}", String::from_utf8_lossy(&out.stderr));
}

fn video_setup(test: &str, clip: &str, extra: &str) -> TestSetup {
    TestSetup::from_asset("standin.toml", test, |t| {
        let t = t.replacen(
            "driver = \"test-pattern\"\nwidth = 640\nheight = 480\nfps = 30",
            &format!("driver = \"video\"\nsource = \"{clip}\"\nwidth = 160\nheight = 120\nfps = 20"),
            1,
        );
        format!("{t}\n{extra}\n")
    })
}

fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.len() as f64
}

#[test]
fn a_video_file_plays_as_a_camera_at_its_own_rate_and_records_faithfully() {
    let _serial = serial();
    let setup = video_setup("camera-video", "clip.mp4", "[recorder]\nepisode_s = 3.0\nreset_s = 0.2");
    let clip = setup.file("clip.mp4");
    make_clip(&clip);
    let (report, dir) = (setup.file("r.json"), setup.file("dataset"));
    let args = [
        "--record",
        dir.to_str().unwrap(),
        "--episodes",
        "1",
        "--duration",
        "30",
        "--report",
        report.to_str().unwrap(),
    ];
    let out = wait_output(setup.spawn(&args), Duration::from_secs(90));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{log}");
    assert!(log.contains("(h264, 160×120 at 20.00 fps) as 160×120, looped"), "{log}");
    let r = read_json(&report);
    let s = &r["streams"][format!("foresight/{}/camera/top/frame", setup.name)];
    let hz = s["rate_hz"].as_f64().unwrap();
    // Over the 3 s a run of one episode lasts, one late frame and its catch-up move the rate by a hertz;
    // as fast as it decodes would be hundreds.
    assert!((17.0..23.0).contains(&hz), "the clip's 20 fps, past its 2 s end (looped): {hz} Hz: {s:#}");
    assert_eq!(s["drops"], 0, "{s:#}");

    // The recorded episode is the clip, frame for frame, from wherever it joined.
    let clip_frames = foresight_data::video::decode(&clip, 0.0, 1e9).unwrap().0;
    assert_eq!(clip_frames.len(), FRAMES);
    let ep = foresight_data::v3::Dataset::open(&dir).unwrap().episode(0, true).unwrap();
    let recorded = &ep.images[0].frames;
    assert!(recorded.len() >= 55, "3 s at 20 fps: {} frames", recorded.len());
    let best =
        |f: &[u8]| (0..FRAMES).map(|k| (k, mean_abs(f, &clip_frames[k]))).min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    let (start, _) = best(&recorded[0]);
    for (i, f) in recorded.iter().enumerate() {
        let want = (start + i) % FRAMES;
        let (got, err) = best(f);
        assert_eq!(got, want, "recorded frame {i} is clip frame {got}, expected {want} (mean abs error {err:.1})");
        assert!(err < 6.0, "recorded frame {i}: mean abs error {err:.1} against the clip");
    }
}

#[test]
fn a_missing_video_source_is_one_line_before_anything_starts() {
    let setup = video_setup("camera-missing", "nowhere.mp4", "");
    let out = wait_output(setup.spawn(&["--duration", "2"]), Duration::from_secs(30));
    assert_eq!(out.status.code(), Some(2));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    let last = log.lines().last().unwrap_or("");
    assert!(last.starts_with("error: ") && last.contains("camera `top`: source `nowhere.mp4` is not a file"), "{log}");
    assert!(last.contains("setup.toml:8:"), "names the camera's line: {log}");
    assert!(setup.processes().is_empty(), "nothing started: {:?}", setup.processes());
}

#[test]
fn four_cameras_capture_together_and_the_report_says_how_far_apart() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin-4cams.toml", "camera-skew", |t| t);
    let report = setup.file("r.json");
    let out =
        wait_output(setup.spawn(&["--duration", "4", "--report", report.to_str().unwrap()]), Duration::from_secs(60));
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{log}");
    let sync = &read_json(&report)["camera_sync"];
    assert_eq!(sync["reference"], "top", "{sync:#}");
    assert_eq!(sync["cameras"].as_array().map(|c| c.len()), Some(4), "{sync:#}");
    // About 3 s of 30 fps after the first second's start-up.
    assert!(sync["sets"].as_u64().unwrap() > 60, "{sync:#}");
    // Four free-running cameras at 30 fps would sit ~20 ms apart (random
    // phases in a 33 ms period); on one clock grid they capture together,
    // and what is left is four processes waking on two cores.
    let p50 = sync["skew_ms"]["p50"].as_f64().unwrap();
    assert!(p50 < 5.0, "frame sets {p50:.1} ms apart at the median: {sync:#}");
    assert!(log.contains("cameras top, left_wrist, right_wrist, front apart"), "{log}");
}

/// An MJPEG stream over HTTP (what IP cameras and `ustreamer` serve): a
/// live source that can be "unplugged" by killing the server.
const MJPEG_SERVER: &str = r#"
import socket, sys, time
from fractions import Fraction
import av, numpy as np
ctx = av.CodecContext.create("mjpeg", "w")
ctx.width, ctx.height, ctx.pix_fmt, ctx.time_base = 160, 120, "yuvj420p", Fraction(1, 30)
srv = socket.socket(); srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
srv.bind(("127.0.0.1", int(sys.argv[1]))); srv.listen(4)
while True:
    conn, _ = srv.accept(); conn.recv(4096)
    conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace;boundary=frame\r\n\r\n")
    i, t0 = 0, time.monotonic()
    try:
        while True:
            img = np.zeros((120, 160, 3), np.uint8); img[:, :, 1] = (7 * i) % 256
            f = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuvj420p")
            jpeg = b"".join(bytes(p) for p in ctx.encode(f))
            conn.sendall(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg) + jpeg + b"\r\n")
            i += 1; time.sleep(max(0.0, t0 + i / 30 - time.monotonic()))
    except (BrokenPipeError, ConnectionResetError):
        conn.close()
"#;

fn mjpeg_server(port: u16) -> std::process::Child {
    Command::new(root().join(".venv/bin/python")).args(["-c", MJPEG_SERVER, &port.to_string()]).spawn().unwrap()
}

#[test]
fn an_unplugged_live_camera_stalls_comes_back_and_its_episode_is_marked() {
    let (r, ds, log) = unplug_run("camera-unplug", "");
    assert!(log.contains("camera `wrist`: lost"), "{log}");
    assert!(log.contains("camera `wrist`: back after"), "{log}");
    assert_eq!(r["nodes"]["wrist"]["restarts"], 0, "the node stayed up: {:#}", r["nodes"]);
    let failures: Vec<&str> = r["failures"].as_array().unwrap().iter().filter_map(|f| f.as_str()).collect();
    let stream = format!("foresight/{}/camera/wrist/frame", r["setup"].as_str().unwrap());
    assert!(
        failures.iter().any(|f| f.contains(&stream) && f.contains("stalled")),
        "the stall is the run's failure: {failures:?}"
    );
    assert!(failures.iter().all(|f| f.contains(&stream)), "and the only one (arms unaffected): {failures:?}");
    assert!(r["streams"][&stream]["messages"].as_u64().unwrap() > 60, "frames before and after: {:#}", r["streams"]);
    assert_eq!(ds.len(), 1, "the episode is kept (camera_loss = mark)");
    let stale = ds.episode_info(0).unwrap().stale_camera_frames;
    // About 2 s of 30 fps rows carried the wrist camera's last frame.
    assert!((30..=120).contains(&stale), "{stale} rows marked stale");
}

#[test]
fn with_camera_loss_discard_the_episode_that_lost_a_camera_is_recorded_again() {
    let (_, ds, log) = unplug_run("camera-unplug-discard", "camera_loss = \"discard\"\n");
    assert!(log.contains("discarded: a camera stopped delivering"), "{log}");
    assert_eq!(ds.len(), 1, "the next episode took its place");
    assert_eq!(ds.episode_info(0).unwrap().stale_camera_frames, 0);
}

/// One episode recorded while the wrist camera's stream is down from 3 s to 5 s.
fn unplug_run(test: &str, recorder: &str) -> (serde_json::Value, foresight_data::v3::Dataset, String) {
    let _serial = serial();
    let port = free_port();
    let wrist = format!(
        "[[camera]]\nname = \"wrist\"\ndriver = \"video\"\nsource = \"http://127.0.0.1:{port}/\"\n\
         input_format = \"mpjpeg\"\nwidth = 160\nheight = 120\nfps = 30\n"
    );
    let setup = TestSetup::from_asset("standin.toml", test, |t| {
        t.replacen("# Joint order", &format!("{wrist}\n# Joint order"), 1)
            + "\n[recorder]\nepisode_s = 7.0\nreset_s = 0.2\n"
            + recorder
    });
    let mut server = mjpeg_server(port);
    std::thread::sleep(Duration::from_millis(1500));
    let (report, dir) = (setup.file("r.json"), setup.file("dataset"));
    let args = ["--record", dir.to_str().unwrap(), "--episodes", "1", "--duration", "40", "--report"];
    let run = setup.spawn(&[&args[..], &[report.to_str().unwrap()]].concat());
    // Unplugged 3 s in, for 2 s.
    std::thread::sleep(Duration::from_secs(3));
    server.kill().unwrap();
    server.wait().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let mut server = mjpeg_server(port);
    let out = wait_output(run, Duration::from_secs(90));
    server.kill().unwrap();
    let _ = server.wait();
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    (read_json(&report), foresight_data::v3::Dataset::open(&dir).unwrap(), log)
}

fn v4l2_setup(test: &str, camera: &str) -> TestSetup {
    TestSetup::from_asset("standin.toml", test, |t| {
        t.replacen("driver = \"test-pattern\"\nwidth = 640\nheight = 480\nfps = 30", camera, 1)
    })
}

#[test]
fn a_v4l2_camera_that_is_not_there_or_misconfigured_is_one_line_before_anything_starts() {
    let cases = [
        (
            "driver = \"v4l2\"\nsource = \"/dev/v4l/by-id/usb-no-such-camera-video-index0\"",
            "camera `top`: no device `/dev/v4l/by-id/usb-no-such-camera-video-index0` (is it plugged in? `foresight camera list`",
        ),
        ("driver = \"v4l2\"", "camera `top`: a v4l2 camera needs `source`"),
        (
            "driver = \"v4l2\"\nsource = \"/dev/null\"\ninput_format = \"v4l2\"",
            "`input_format` and `input_options` are FFmpeg's (driver = \"video\"); a v4l2 camera takes `pixel_format`",
        ),
        ("driver = \"test-pattern\"\npixel_format = \"yuyv\"", "`pixel_format` and `controls` are for driver = \"v4l2\""),
    ];
    for (i, (camera, want)) in cases.into_iter().enumerate() {
        let setup = v4l2_setup(&format!("v4l2-missing-{i}"), camera);
        let out = wait_output(setup.spawn(&["--duration", "2"]), Duration::from_secs(30));
        let log = String::from_utf8_lossy(&out.stderr).into_owned();
        let last = log.lines().last().unwrap_or("");
        assert_eq!(out.status.code(), Some(2), "{log}");
        assert!(last.starts_with("error: ") && last.contains(want), "{camera}: {log}");
        assert!(last.contains("setup.toml:"), "names the camera's line: {log}");
        assert!(setup.processes().is_empty(), "nothing started: {:?}", setup.processes());
    }
    // Something that is there but not a camera: the node says so.
    let setup = v4l2_setup("v4l2-not-a-camera", "driver = \"v4l2\"\nsource = \"/dev/null\"");
    let out = Command::new(bin())
        .args(["camera", "preview", "--setup", setup.path.to_str().unwrap(), "--camera", "top", "--frames", "1"])
        .args(["--out", setup.file("preview").to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("camera `top`: cannot open `/dev/null`: ")
            && err.contains("not a V4L2 device"),
        "{err}"
    );
}

#[test]
fn camera_preview_saves_a_setups_camera_alone_and_camera_list_answers() {
    let setup = video_setup("camera-preview", "clip.mp4", "");
    let clip = setup.file("clip.mp4");
    make_clip(&clip);
    let out_dir = setup.file("preview");
    let out = Command::new(bin())
        .args(["camera", "preview", "--setup", setup.path.to_str().unwrap(), "--camera", "top", "--frames", "3"])
        .args(["--out", out_dir.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("(h264, 160×120 at 20.00 fps) as 160×120"), "{text}");
    let clip_frames = foresight_data::video::decode(&clip, 0.0, 1e9).unwrap().0;
    for (k, want) in clip_frames.iter().take(3).enumerate() {
        let png = image::open(out_dir.join(format!("top-{k}.png"))).unwrap().to_rgb8();
        assert_eq!(png.dimensions(), (160, 120));
        let err = mean_abs(png.as_raw(), want);
        assert!(err < 6.0, "preview frame {k} is the clip's frame {k}: mean abs error {err:.1}");
    }
    let out = Command::new(bin())
        .args(["camera", "preview", "--setup", setup.path.to_str().unwrap(), "--camera", "side"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("no [[camera]] named `side` (cameras: top)"), "{err}");

    // This machine may have no camera at all; the listing says what it found either way.
    let out = Command::new(bin()).args(["camera", "list", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let listed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let devices = listed["v4l2"].as_array().expect("a list of devices");
    eprintln!("camera list found {} V4L2 device(s) here", devices.len());
    for d in devices {
        assert!(d["path"].as_str().is_some_and(|p| p.starts_with("/dev/")), "{d:#}");
    }
}
