//! `foresight camera list` (every V4L2 capture device and its modes, and
//! every RealSense by serial, each with a `[[camera]]` to paste) and `foresight camera preview` (one camera of a
//! setup alone: a few frames to PNG, its mode and its measured rate).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Subcommand;
use foresight_drivers::camera::{realsense, v4l2};
use foresight_drivers::camera::{RealsenseCamera, RealsenseRead, TestPattern, V4l2Capture, VideoInput, VideoSource};
use foresight_runtime::setup::{CameraDriver, Setup};

#[derive(Subcommand, Debug)]
pub enum CameraCommand {
    /// Every V4L2 capture device (formats, sizes and rates) and every
    /// RealSense (serial, colour modes), with a `[[camera]]` for each.
    List {
        #[arg(long)]
        json: bool,
    },
    /// Opens one camera of a setup alone and saves a few frames as PNG
    /// (a RealSense's depth too, as 16-bit PNG in millimetres).
    Preview {
        #[arg(long)]
        setup: PathBuf,
        #[arg(long)]
        camera: String,
        #[arg(long, default_value_t = 5)]
        frames: usize,
        /// Where the PNGs go (`<camera>-<n>.png`).
        #[arg(long, default_value = ".")]
        out: PathBuf,
    },
}

pub fn run(command: &CameraCommand) -> anyhow::Result<()> {
    match command {
        CameraCommand::List { json } => list(*json),
        CameraCommand::Preview { setup, camera, frames, out } => preview(setup, camera, *frames, out),
    }
}

fn list(json: bool) -> anyhow::Result<()> {
    let (devices, mut problems) = v4l2::list();
    let realsense = realsense::list().unwrap_or_else(|e| {
        problems.push(format!("RealSense: {e}"));
        Vec::new()
    });
    if json {
        let rs: Vec<_> = realsense
            .iter()
            .map(|d| {
                serde_json::json!({ "serial": d.serial, "name": d.name, "firmware": d.firmware, "usb": d.usb, "modes": d.modes })
            })
            .collect();
        let out = serde_json::json!({ "v4l2": devices, "realsense": rs, "problems": problems });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    if devices.is_empty() {
        println!("no V4L2 capture devices (nothing under /dev/video* answers as a camera)");
    }
    for (k, d) in devices.iter().enumerate() {
        println!("{}: {} ({}, {})", d.path.display(), d.card, d.driver, d.bus_info);
        for link in &d.links {
            println!("  also {}", link.display());
        }
        for f in &d.formats {
            println!("  {} ({}): {}", f.fourcc, f.description, f.modes_text());
        }
        println!("\n{}", indent(&d.suggested_camera(&format!("cam{k}"))));
    }
    if realsense.is_empty() {
        println!("no RealSense connected");
    }
    for (k, d) in realsense.iter().enumerate() {
        println!("RealSense {} ({}, firmware {}, USB {})", d.serial, d.name, d.firmware, d.usb);
        println!("  colour: {}", d.modes.join(" "));
        // The first 640×480 mode at 30 fps if it has one, as the paper's policy sees.
        let (w, h, fps) = d
            .modes
            .iter()
            .filter_map(|m| parse_mode(m))
            .find(|&(w, h, f)| (w, h, f) == (640, 480, 30))
            .or_else(|| d.modes.first().and_then(|m| parse_mode(m)))
            .unwrap_or((640, 480, 30));
        let suggested = format!(
            "[[camera]]\nname = \"rs{k}\"\ndriver = \"realsense\"\nserial = \"{}\"\nwidth = {w}\nheight = {h}\nfps = {fps}\ndepth = false\n",
            d.serial
        );
        println!("\n{}", indent(&suggested));
    }
    for p in &problems {
        println!("could not ask: {p}");
    }
    Ok(())
}

/// `WxH@fps` → (w, h, fps).
fn parse_mode(m: &str) -> Option<(u32, u32, u32)> {
    let (size, fps) = m.split_once('@')?;
    let (w, h) = size.split_once('x')?;
    Some((w.parse().ok()?, h.parse().ok()?, fps.parse().ok()?))
}

fn indent(text: &str) -> String {
    text.lines().map(|l| format!("    {l}\n")).collect()
}

/// Fills the buffer with frame `k`.
type Grab = dyn FnMut(&mut [u8], usize) -> anyhow::Result<()>;

fn preview(setup_path: &Path, camera: &str, frames: usize, out: &Path) -> anyhow::Result<()> {
    let setup = Setup::load(setup_path)?;
    let Some(spec) = setup.camera.iter().find(|c| c.name.get_ref() == camera) else {
        let names: Vec<String> = setup.cameras().into_iter().map(|c| c.name).collect();
        bail!("{}: no [[camera]] named `{camera}` (cameras: {})", setup_path.display(), names.join(", "));
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (w, h) = (spec.width, spec.height);
    let mut frame = vec![0u8; (w * h * 3) as usize];
    let t0 = Instant::now();
    let mut grab: Box<Grab> = match spec.driver {
        CameraDriver::TestPattern => {
            println!("camera `{camera}`: test pattern, {w}×{h}");
            let pattern = TestPattern::new(w, h);
            Box::new(move |buf, k| {
                pattern.render(k as u64, buf);
                Ok(())
            })
        }
        CameraDriver::Video => {
            let input = VideoInput {
                source: setup.camera_source(spec).expect("checked by the setup"),
                input_format: spec.input_format.clone(),
                options: spec.input_options.clone(),
                looped: spec.looped,
            };
            check_v4l2_mode(camera, &input)?;
            let mut source = VideoSource::open(camera, &input, w, h)?;
            println!(
                "camera `{camera}`: {} ({}, {}×{} at {:.2} fps) as {w}×{h}",
                input.source, source.codec, source.native_size.0, source.native_size.1, source.rate_hz
            );
            Box::new(move |buf, _| match source.next_into(buf)? {
                Some(_) => Ok(()),
                None => bail!("the source ended"),
            })
        }
        CameraDriver::V4l2 => {
            let req = crate::nodes::camera::v4l2_request(&setup, spec);
            let mut device = V4l2Capture::open(camera, &req)?;
            println!("camera `{camera}`: {} ({}), {device:?}", req.device.display(), device.card);
            Box::new(move |buf, _| {
                let converted = device.read_frame(std::time::Duration::from_secs(2), |raw| raw.to_rgb(buf))?;
                match converted {
                    Some(r) => Ok(r?),
                    None => bail!("no frame within 2 s"),
                }
            })
        }
        CameraDriver::Realsense => {
            let req = crate::nodes::camera::realsense_request(&setup, spec);
            let mut device = RealsenseCamera::open(camera, &req)?;
            println!("camera `{camera}`: {} {}, {w}×{h} at {} fps", device.model, device.serial, spec.fps);
            let mut depth = vec![0u8; device.depth_len()];
            let (out, camera) = (out.to_path_buf(), camera.to_string());
            Box::new(move |buf, k| match device.read_into(2000, buf, &mut depth)? {
                RealsenseRead::Frame(f) if f.has_depth => {
                    // Depth as a 16-bit grey PNG, one level per millimetre.
                    let path = out.join(format!("{camera}_depth-{k}.png"));
                    image::save_buffer(&path, &depth, w, h, image::ExtendedColorType::L16)
                        .with_context(|| format!("writing {}", path.display()))?;
                    println!("  {}", path.display());
                    Ok(())
                }
                RealsenseRead::Frame(_) => Ok(()),
                RealsenseRead::Nothing => bail!("no frame within 2 s"),
                RealsenseRead::Ended => bail!("the recording ended"),
            })
        }
    };
    for k in 0..frames {
        grab(&mut frame, k)?;
        let path = out.join(format!("{camera}-{k}.png"));
        image::save_buffer(&path, &frame, w, h, image::ExtendedColorType::Rgb8)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("  {}", path.display());
    }
    let s = t0.elapsed().as_secs_f64();
    println!("{frames} frames in {s:.2} s ({:.1} fps, opening included)", frames as f64 / s.max(1e-9));
    Ok(())
}

/// A V4L2 device asked for a mode it does not offer: one line that says
/// which it does, before FFmpeg's own message (`Invalid argument`).
pub fn check_v4l2_mode(camera: &str, input: &VideoInput) -> anyhow::Result<()> {
    if input.input_format.as_deref() != Some("v4l2") {
        return Ok(());
    }
    let want = v4l2::WantedMode::from_options(&input.options).map_err(|e| anyhow::anyhow!("camera `{camera}`: {e}"))?;
    let path = Path::new(&input.source);
    if !path.exists() {
        bail!(
            "camera `{camera}`: {}: no such device (`foresight camera list` shows the cameras there are)",
            input.source
        );
    }
    match v4l2::probe(path) {
        Ok(Some(device)) => device.check(&want).map_err(|e| anyhow::anyhow!("camera `{camera}`: {e}")),
        Ok(None) => bail!(
            "camera `{camera}`: {}: not a video capture device (a UVC camera's second node is its metadata)",
            input.source
        ),
        // Could not ask (busy, permissions): FFmpeg will say what it finds.
        Err(e) => {
            tracing::warn!("{}: could not list its modes ({e}); opening it anyway", input.source);
            Ok(())
        }
    }
}
