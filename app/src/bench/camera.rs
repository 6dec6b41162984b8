//! `foresight bench camera`: what a camera frame costs on the way to the
//! bus. Conversion (YUYV and MJPEG into RGB, as `driver = "v4l2"` does into
//! the loaned slice) at 640×480 and 1280×720, and a whole run with four
//! `video` cameras at 30 fps, two stand-in arm pairs in teleop and the
//! recorder on: frames dropped, and the CPU each camera node used (from the
//! run's report).
//!
//! Inputs are made with PyAV: a frame of the test pattern with noise
//! (webcam-like detail, so the JPEG is webcam-sized), MJPEG at FFmpeg's
//! quality scale 4, and a 640×480 30 fps clip for the run.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use foresight_drivers::camera::convert::{mjpeg_to_rgb, yuyv_to_rgb};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct Conversion {
    format: &'static str,
    width: usize,
    height: usize,
    input_bytes: usize,
    p50_ms: f64,
    p99_ms: f64,
}

#[derive(Debug, Serialize)]
struct CameraRun {
    cameras: usize,
    fps: f64,
    seconds: f64,
    frames_published: Vec<u64>,
    /// Sequence gaps the console (a subscriber) saw per camera.
    dropped: Vec<u64>,
    /// Frames the recorder missed per camera (its own log's count).
    recorder_missed: Vec<u64>,
    /// CPU per camera node, cores (1.0 = one core busy).
    cpu_cores: Vec<f64>,
    ok: bool,
}

#[derive(Debug, Serialize)]
struct CameraBench {
    cpu: String,
    conversions: Vec<Conversion>,
    run: Option<CameraRun>,
}

const INPUTS: &str = r#"
import sys, fractions, av, numpy as np
out = sys.argv[1]
rng = np.random.default_rng(0)
def picture(w, h, k=0):
    x = np.linspace(0, 1, w)[None, :, None]; y = np.linspace(0, 1, h)[:, None, None]
    img = np.concatenate([x * 255 + 0 * y, y * 255 + 0 * x, ((x + y + k / 30) % 1) * 255], 2)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)
for w, h in [(640, 480), (1280, 720)]:
    f = av.VideoFrame.from_ndarray(picture(w, h), format="rgb24")
    y = f.reformat(format="yuyv422"); p = y.planes[0]
    open(f"{out}/{w}x{h}.yuyv", "wb").write(b"".join(bytes(p)[r * p.line_size : r * p.line_size + 2 * w] for r in range(h)))
    enc = av.CodecContext.create("mjpeg", "w"); enc.width, enc.height, enc.pix_fmt = w, h, "yuvj422p"
    enc.time_base = fractions.Fraction(1, 30); enc.options = {"qscale": "4"}; enc.flags |= av.codec.context.Flags.qscale
    j = f.reformat(format="yuvj422p"); j.pts = 0
    open(f"{out}/{w}x{h}.jpg", "wb").write(b"".join(bytes(p) for p in enc.encode(j)) + b"".join(bytes(p) for p in enc.encode(None)))
c = av.open(f"{out}/clip.mp4", "w"); s = c.add_stream("libx264", rate=30); s.width, s.height, s.pix_fmt = 640, 480, "yuv420p"
s.options = {"crf": "23", "preset": "veryfast"}
for k in range(150):
    for p in s.encode(av.VideoFrame.from_ndarray(picture(640, 480, k), format="rgb24")): c.mux(p)
for p in s.encode(): c.mux(p)
c.close()
"#;

pub fn run(json: bool, runs: usize, seconds: f64) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("foresight-bench-camera-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let python = foresight_runtime::python::venv_python();
    let out = Command::new(&python)
        .args(["-c", INPUTS])
        .arg(&dir)
        .output()
        .with_context(|| format!("{}", python.display()))?;
    if !out.status.success() {
        bail!("making the inputs with PyAV: {}", String::from_utf8_lossy(&out.stderr));
    }
    let mut conversions = Vec::new();
    for (w, h) in [(640usize, 480usize), (1280, 720)] {
        let mut rgb = vec![0u8; w * h * 3];
        let yuyv = std::fs::read(dir.join(format!("{w}x{h}.yuyv")))?;
        let jpeg = std::fs::read(dir.join(format!("{w}x{h}.jpg")))?;
        let t = time(runs, || yuyv_to_rgb(&yuyv, w, h, w * 2, &mut rgb).map_err(anyhow::Error::from))?;
        conversions.push(Conversion {
            format: "yuyv",
            width: w,
            height: h,
            input_bytes: yuyv.len(),
            p50_ms: t.0,
            p99_ms: t.1,
        });
        let t = time(runs, || mjpeg_to_rgb(&jpeg, w, h, &mut rgb).map_err(anyhow::Error::from))?;
        conversions.push(Conversion {
            format: "mjpeg",
            width: w,
            height: h,
            input_bytes: jpeg.len(),
            p50_ms: t.0,
            p99_ms: t.1,
        });
    }
    let run = if seconds > 0.0 { Some(four_cameras(&dir, seconds)?) } else { None };
    let result = CameraBench { cpu: crate::bench::policy::cpu_model(), conversions, run };
    let _ = std::fs::remove_dir_all(&dir);
    if json {
        println!("{}", serde_json::to_string_pretty(&result)?);
        return Ok(());
    }
    println!("camera frames on {}", result.cpu);
    for c in &result.conversions {
        println!(
            "  {:>5} {}×{} → RGB: p50 {:.2} ms, p99 {:.2} ms ({} KB in)",
            c.format,
            c.width,
            c.height,
            c.p50_ms,
            c.p99_ms,
            c.input_bytes / 1024
        );
    }
    if let Some(r) = &result.run {
        println!(
            "  {} video cameras at {} fps, recording, {} s: {}",
            r.cameras,
            r.fps,
            r.seconds,
            if r.ok { "ok" } else { "the run reported failures" }
        );
        for k in 0..r.cameras {
            println!(
                "    cam{k}: {} frames, {} dropped, {} missed by the recorder, CPU {:.0} % of a core",
                r.frames_published[k],
                r.dropped[k],
                r.recorder_missed[k],
                100.0 * r.cpu_cores[k]
            );
        }
    }
    Ok(())
}

/// (p50, p99) in ms over `runs` calls, after a warm-up call.
fn time(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    f()?;
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Ok((at(0.5), at(0.99)))
}

fn four_cameras(dir: &Path, seconds: f64) -> Result<CameraRun> {
    let cameras = 4;
    // Two stand-in followers driven by scripted leaders: what a recording's rows need beside the cameras.
    let mut setup = String::from("name = \"bench-camera\"\ncontrol_hz = 30\n");
    for side in ["left", "right"] {
        let limits = "lower = [-3.14, -1.85, -1.76, -3.14, -1.87, -3.14, 0.0]\nupper = [3.14, 1.26, 1.61, 3.14, 2.23, 3.14, 1.0]";
        setup += &format!(
            "\n[[arm]]\nname = \"{side}\"\ndriver = \"standin\"\n{limits}\nmax_step = 0.1\n\n[[leader]]\nname = \"leader-{side}\"\ndriver = \"waves\"\n{limits}\nperiod_s = 6.0\namplitude = 0.3\n\n[[teleop]]\nleader = \"leader-{side}\"\nfollower = \"{side}\"\n"
        );
    }
    for k in 0..cameras {
        setup += &format!(
            "\n[[camera]]\nname = \"cam{k}\"\ndriver = \"video\"\nsource = \"clip.mp4\"\nwidth = 640\nheight = 480\nfps = 30\n"
        );
    }
    setup += "\n[recorder]\nfps = 30\nepisode_s = 600\n";
    let setup_path = dir.join("setup.toml");
    std::fs::write(&setup_path, setup)?;
    let report = dir.join("report.json");
    let data: PathBuf = dir.join("data");
    let exe = std::env::current_exe()?;
    let out = Command::new(exe)
        .args(["run", "--headless", "--setup"])
        .arg(&setup_path)
        .args(["--duration", &seconds.to_string(), "--record"])
        .arg(&data)
        .arg("--report")
        .arg(&report)
        .output()?;
    let text = std::fs::read_to_string(&report)
        .with_context(|| format!("the run wrote no report: {}", String::from_utf8_lossy(&out.stderr)))?;
    let r: serde_json::Value = serde_json::from_str(&text)?;
    let names: Vec<String> = (0..cameras).map(|k| format!("cam{k}")).collect();
    // A figure the report lacks is an error, not a zero.
    let stream = |name: &str, key: &str| -> Result<u64> {
        let streams = r["streams"].as_object().context("the report has no streams")?;
        let suffix = format!("/camera/{name}/frame");
        let (_, s) =
            streams.iter().find(|(k, _)| k.ends_with(&suffix)).with_context(|| format!("no stream {suffix}"))?;
        s[key].as_u64().with_context(|| format!("stream {suffix} has no `{key}`"))
    };
    let each = |key: &str| names.iter().map(|n| stream(n, key)).collect::<Result<Vec<_>>>();
    Ok(CameraRun {
        cameras,
        fps: 30.0,
        seconds,
        frames_published: each("messages")?,
        dropped: each("drops")?,
        recorder_missed: recorder_missed(&String::from_utf8_lossy(&out.stderr), cameras)?,
        cpu_cores: names
            .iter()
            .map(|n| r["nodes"][n]["cpu_cores"].as_f64().with_context(|| format!("node {n} has no cpu_cores")))
            .collect::<Result<_>>()?,
        ok: r["ok"].as_bool().context("the report has no `ok`")?,
    })
}

/// The recorder's last word: "… frames it missed per camera: cam0 0, cam1 2".
fn recorder_missed(log: &str, cameras: usize) -> Result<Vec<u64>> {
    let key = "frames it missed per camera: ";
    let Some(line) = log.lines().rev().find_map(|l| l.split_once(key).map(|(_, rest)| rest)) else {
        bail!("the run's recorder did not say what it missed:\n{log}");
    };
    let counts: BTreeMap<&str, u64> = line
        .split(';')
        .next()
        .unwrap_or("")
        .split(", ")
        .filter_map(|part| part.trim().rsplit_once(' '))
        .filter_map(|(name, n)| Some((name, n.parse().ok()?)))
        .collect();
    (0..cameras)
        .map(|k| {
            counts.get(format!("cam{k}").as_str()).copied().with_context(|| format!("no count for cam{k}: {line}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_recorders_count_is_read_per_camera() {
        let log = "[recorder] INFO recorder stopped: 1 episodes saved in this run; frames it missed per camera: cam0 0, cam1 3; sim steps recorded without their own frame: 0";
        assert_eq!(super::recorder_missed(log, 2).unwrap(), vec![0, 3]);
        assert!(super::recorder_missed("nothing", 1).is_err());
    }
}
