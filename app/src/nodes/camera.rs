//! The camera node: one frame per period, written into a loaned
//! shared-memory slice (no copy on the way to any subscriber).
//!
//! A test pattern renders straight into the slice at the setup's rate. A
//! video source paces a file by its frames' presentation times (looping on
//! with the times carried on) and publishes a live source's frames as they
//! arrive; each frame's capture time is when it was due (a file) or read (live).
//! Paced sources tick on the machine's clock grid ([`Ticker::aligned`]), so
//! a setup's cameras at one rate capture at the same instants. A V4L2
//! webcam's frames carry the driver's capture time and are decoded straight
//! into the slice; a corrupt one is dropped and counted. A RealSense's
//! colour (and aligned depth, on `<name>_depth`) carry the device's capture
//! time where it stamps frames on the host's clock.

use std::time::Duration;

use foresight_drivers::camera::{
    CameraError, RealsenseCamera, RealsenseRead, RealsenseRequest, TestPattern, V4l2Capture, V4l2PixelFormat,
    V4l2Request, VideoInput, VideoSource,
};
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::{now_ns, Ticker};
use foresight_runtime::msg::{FrameHeader, PixelFormat};
use foresight_runtime::setup::{CameraDriver, CameraSpec, Setup, V4l2Format};

use crate::signals;

pub fn run(bus: &Bus, setup: &Setup, spec: &CameraSpec) -> anyhow::Result<()> {
    match spec.driver {
        CameraDriver::TestPattern => run_pattern(bus, spec),
        CameraDriver::Video => run_video(bus, setup, spec),
        CameraDriver::V4l2 => run_v4l2(bus, setup, spec),
        CameraDriver::Realsense => run_realsense(bus, setup, spec),
    }
}

fn run_pattern(bus: &Bus, spec: &CameraSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let pattern = TestPattern::new(spec.width, spec.height);
    let mut out = bus.slice_publisher::<FrameHeader>(&topic::camera_frame(name), pattern.len())?;
    // On the machine's grid: cameras at one rate capture together.
    let mut ticker = Ticker::aligned(spec.fps, 0.0);
    tracing::info!("camera `{name}` up: {}×{} at {} fps", spec.width, spec.height, spec.fps);
    let mut index = 0u64;
    while !signals::stop_requested() {
        ticker.wait();
        let mut header = FrameHeader::new(spec.width, spec.height, PixelFormat::Rgb8);
        header.header.timestamp_ns = now_ns();
        out.publish_with(header, pattern.len(), |buf| pattern.render(index, buf))?;
        index += 1;
    }
    Ok(())
}

fn run_video(bus: &Bus, setup: &Setup, spec: &CameraSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let source_name = setup.camera_source(spec).expect("checked by the setup");
    // A file is paced by its own times; a device or a stream delivers in real time.
    let live = spec.input_format.is_some() || source_name.contains("://");
    let input = VideoInput {
        source: source_name,
        input_format: spec.input_format.clone(),
        options: spec.input_options.clone(),
        // A live source that ends is lost (unplugged, the stream down), not over.
        looped: spec.looped && !live,
    };
    crate::camera_tools::check_v4l2_mode(name, &input)?;
    let mut source = VideoSource::open(name, &input, spec.width, spec.height)?;
    let len = source.frame_len();
    let mut out = bus.slice_publisher::<FrameHeader>(&topic::camera_frame(name), len)?;
    tracing::info!(
        "camera `{name}` up: {} ({}, {}×{} at {:.2} fps) as {}×{}{}",
        input.source,
        source.codec,
        source.native_size.0,
        source.native_size.1,
        source.rate_hz,
        spec.width,
        spec.height,
        if live {
            ", live"
        } else if input.looped {
            ", looped"
        } else {
            ""
        }
    );
    if !live && source.rate_hz > 0.0 && (source.rate_hz - spec.fps).abs() > 0.01 * spec.fps {
        tracing::warn!(
            "camera `{name}`: {} runs at {:.2} fps, the setup says {}: a recording counts off-period frames; set fps = {:.2}",
            input.source,
            source.rate_hz,
            spec.fps,
            source.rate_hz
        );
    }
    // Without times of its own, a file plays at the setup's rate.
    let fallback_period = 1.0 / if source.rate_hz > 0.0 { source.rate_hz } else { spec.fps };
    let mut frame = vec![0u8; len];
    // A file starts on the machine's grid at its rate, like the test pattern.
    let start_ns = Ticker::aligned(1.0 / fallback_period, 0.0).next_ns();
    let (mut first_pts, mut carried_s, mut last_pts, mut frames) = (None, 0.0f64, 0.0f64, 0u64);
    while !signals::stop_requested() {
        let f = match source.next_into(&mut frame) {
            Ok(Some(f)) => f,
            Ok(None) if !live => {
                tracing::info!("camera `{name}`: {} ended after {frames} frames", input.source);
                while !signals::stop_requested() {
                    std::thread::sleep(Duration::from_millis(20));
                }
                break;
            }
            Err(e) if !live => return Err(e.into()),
            lost => {
                let why = match lost {
                    Err(e) => e.to_string(),
                    _ => format!("{} stopped after {frames} frames", input.source),
                };
                drop(source);
                match reopen(name, &why, || VideoSource::open(name, &input, spec.width, spec.height)) {
                    Some(s) => {
                        source = s;
                        continue;
                    }
                    None => break,
                }
            }
        };
        let pts = f.pts_s.unwrap_or(frames as f64 * fallback_period);
        if f.restarted {
            // The loop goes on where the last pass ended, one period later.
            carried_s += last_pts - first_pts.unwrap_or(0.0) + fallback_period;
            first_pts = Some(pts);
        }
        let first = *first_pts.get_or_insert(pts);
        last_pts = pts;
        let stamp = if live {
            now_ns()
        } else {
            let due = start_ns + ((carried_s + pts - first).max(0.0) * 1e9) as u64;
            let now = now_ns();
            if due > now {
                std::thread::sleep(Duration::from_nanos(due - now));
            }
            due
        };
        let mut header = FrameHeader::new(spec.width, spec.height, PixelFormat::Rgb8);
        header.header.timestamp_ns = stamp;
        out.publish_with(header, len, |buf| buf.copy_from_slice(&frame))?;
        frames += 1;
    }
    Ok(())
}

/// A live source that was lost: tries it again every half second until it
/// answers (Some) or the run stops (None). The stream stalls meanwhile, and
/// the console reports the stall; the node stays up, so nothing restarts.
fn reopen<T>(name: &str, why: &str, open: impl Fn() -> Result<T, CameraError>) -> Option<T> {
    tracing::warn!("camera `{name}`: lost ({why}); opening it again every 0.5 s");
    let lost = std::time::Instant::now();
    let mut last_said = lost;
    while !signals::stop_requested() {
        std::thread::sleep(Duration::from_millis(500));
        match open() {
            Ok(s) => {
                tracing::info!("camera `{name}`: back after {:.1} s", lost.elapsed().as_secs_f64());
                return Some(s);
            }
            Err(e) if last_said.elapsed() >= Duration::from_secs(10) => {
                tracing::warn!("camera `{name}`: still gone after {:.0} s: {e}", lost.elapsed().as_secs_f64());
                last_said = std::time::Instant::now();
            }
            Err(_) => {}
        }
    }
    None
}

pub fn v4l2_request(setup: &Setup, spec: &CameraSpec) -> V4l2Request {
    V4l2Request {
        device: setup.camera_source(spec).expect("checked by the setup").into(),
        format: match spec.pixel_format.unwrap_or_default() {
            V4l2Format::Mjpeg => V4l2PixelFormat::Mjpeg,
            V4l2Format::Yuyv => V4l2PixelFormat::Yuyv,
        },
        width: spec.width,
        height: spec.height,
        fps: spec.fps,
        controls: spec.controls.clone(),
    }
}

fn run_v4l2(bus: &Bus, setup: &Setup, spec: &CameraSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let req = v4l2_request(setup, spec);
    let mut camera = V4l2Capture::open(name, &req)?;
    let len = spec.width as usize * spec.height as usize * 3;
    let mut out = bus.slice_publisher::<FrameHeader>(&topic::camera_frame(name), len)?;
    tracing::info!("camera `{name}` up: {} ({}), {camera:?}", req.device.display(), camera.card);
    let (mut published, mut corrupt, mut driver_dropped) = (0u64, 0u64, 0u64);
    let mut last_sequence: Option<u32> = None;
    let mut last_warned: Option<std::time::Instant> = None;
    while !signals::stop_requested() {
        let got = camera.read_frame(Duration::from_millis(500), |raw| {
            let read_ns = now_ns();
            if let Some(prev) = last_sequence {
                driver_dropped += u64::from(raw.sequence.wrapping_sub(prev).saturating_sub(1));
            }
            last_sequence = Some(raw.sequence);
            if raw.corrupted {
                return Ok(Err("the driver marked it corrupted".to_string()));
            }
            let mut header = FrameHeader::new(spec.width, spec.height, PixelFormat::Rgb8);
            // The driver's capture time, unless it cannot be one on this clock.
            header.header.timestamp_ns =
                raw.timestamp_ns.filter(|&t| t <= read_ns && read_ns - t < 1_000_000_000).unwrap_or(read_ns);
            let sent = out.try_publish_with(header, len, |buf| raw.to_rgb(buf));
            sent.map(|r| r.map_err(|e| e.to_string()))
        });
        match got {
            Ok(None) => {} // Nothing within 0.5 s: the console sees the stall.
            Ok(Some(Ok(Ok(())))) => published += 1,
            Ok(Some(Ok(Err(why)))) => {
                corrupt += 1;
                if last_warned.is_none_or(|t| t.elapsed() >= Duration::from_secs(5)) {
                    tracing::warn!("camera `{name}`: frame dropped ({why}); {corrupt} so far");
                    last_warned = Some(std::time::Instant::now());
                }
            }
            Ok(Some(Err(bus))) => return Err(bus.into()),
            Err(e) => {
                drop(camera);
                last_sequence = None;
                match reopen(name, &e.to_string(), || V4l2Capture::open(name, &req)) {
                    Some(c) => camera = c,
                    None => break,
                }
            }
        }
    }
    tracing::info!(
        "camera `{name}`: {published} frames published, {corrupt} dropped as corrupt, {driver_dropped} dropped by the driver"
    );
    Ok(())
}

pub fn realsense_request(setup: &Setup, spec: &CameraSpec) -> RealsenseRequest {
    RealsenseRequest {
        serial: spec.serial.clone(),
        recording: spec.source.as_ref().and(setup.camera_source(spec)),
        width: spec.width,
        height: spec.height,
        fps: spec.fps,
        depth: spec.depth,
        looped: spec.looped,
    }
}

fn run_realsense(bus: &Bus, setup: &Setup, spec: &CameraSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let req = realsense_request(setup, spec);
    let mut camera = RealsenseCamera::open(name, &req)?;
    let (mut rgb, mut depth) = (vec![0u8; camera.rgb_len()], vec![0u8; camera.depth_len()]);
    let mut out = bus.slice_publisher::<FrameHeader>(&topic::camera_frame(name), rgb.len())?;
    let mut depth_out = match req.depth {
        true => Some(bus.slice_publisher::<FrameHeader>(&topic::camera_frame(&format!("{name}_depth")), depth.len())?),
        false => None,
    };
    tracing::info!(
        "camera `{name}` up: {} {} ({}×{} at {} fps{})",
        camera.model,
        camera.serial,
        spec.width,
        spec.height,
        spec.fps,
        if req.depth { ", depth aligned as `_depth`" } else { "" }
    );
    let (mut published, mut device_dropped, mut last_number) = (0u64, 0u64, None::<u64>);
    while !signals::stop_requested() {
        let frame = match camera.read_into(500, &mut rgb, &mut depth) {
            Ok(RealsenseRead::Frame(f)) => f,
            Ok(RealsenseRead::Nothing) => continue, // The console sees the stall.
            Ok(RealsenseRead::Ended) => {
                tracing::info!("camera `{name}`: the recording ended after {published} frames");
                while !signals::stop_requested() {
                    std::thread::sleep(Duration::from_millis(20));
                }
                break;
            }
            Err(e) => {
                drop(camera);
                last_number = None;
                match reopen(name, &e.to_string(), || RealsenseCamera::open(name, &req)) {
                    Some(c) => {
                        camera = c;
                        continue;
                    }
                    None => break,
                }
            }
        };
        let read_ns = now_ns();
        if let Some(prev) = last_number {
            device_dropped += frame.number.saturating_sub(prev).saturating_sub(1);
        }
        last_number = Some(frame.number);
        // The device's capture time on the host clock, unless it gives none or an odd one.
        let age_ns = frame.age_s.filter(|a| (0.0..1.0).contains(a)).map_or(0, |a| (a * 1e9) as u64);
        let stamp = read_ns - age_ns;
        let mut header = FrameHeader::new(spec.width, spec.height, PixelFormat::Rgb8);
        header.header.timestamp_ns = stamp;
        out.publish_with(header, rgb.len(), |buf| buf.copy_from_slice(&rgb))?;
        if let (Some(d), true) = (depth_out.as_mut(), frame.has_depth) {
            let mut header = FrameHeader::new(spec.width, spec.height, PixelFormat::Depth16);
            header.header.timestamp_ns = stamp;
            d.publish_with(header, depth.len(), |buf| buf.copy_from_slice(&depth))?;
        }
        published += 1;
    }
    tracing::info!("camera `{name}`: {published} frames published, {device_dropped} dropped by the device");
    Ok(())
}
