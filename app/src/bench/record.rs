//! `foresight bench record`: recording test-pattern cameras (default four at
//! 480×640, 50 Hz) with 14 state and action values into a LeRobotDataset,
//! in one process, paced by the wall clock as a live recording is.
//!
//! Reports frames the recording loop could not take in time (its period
//! overran: a live camera would have dropped them), how fast the encoders
//! run against real time, the time from "stop" to "episode saved", and the
//! disk bytes per minute of recording.

use std::time::Instant;

use anyhow::Result;
use foresight_data::v3::{self, CameraSpec, DatasetSpec, DatasetWriter};
use foresight_data::video::VideoSettings;
use foresight_drivers::camera::TestPattern;
use foresight_runtime::clock::{now_ns, Ticker};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct RecordResult {
    cameras: usize,
    width: u32,
    height: u32,
    fps: u32,
    seconds: f64,
    frames: usize,
    /// Ticks the loop reached more than one period late.
    dropped_frames: usize,
    /// Video frames encoded per second over frames per second needed
    /// (all cameras), measured flat out on a separate episode.
    encoder_realtime_factor: f64,
    stop_to_saved_s: f64,
    bytes_per_minute: f64,
    preset: String,
}

fn dir_bytes(dir: &std::path::Path) -> u64 {
    v3::files_under(dir).iter().filter_map(|p| p.metadata().ok()).map(|m| m.len()).sum()
}

pub fn run(json: bool, seconds: f64, cameras: usize, preset: &str) -> Result<()> {
    let (width, height, fps) = (640u32, 480u32, 50u32);
    let dir = std::env::temp_dir().join(format!("foresight-bench-record-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let names: Vec<String> = (0..14).map(|j| format!("q{j}")).collect();
    let spec = DatasetSpec {
        fps,
        robot_type: "bench".into(),
        state_names: names.clone(),
        action_names: names,
        cameras: (0..cameras).map(|k| CameraSpec { name: format!("cam{k}"), width, height }).collect(),
    };
    let video = VideoSettings { preset: preset.into(), ..VideoSettings::default() };
    let mut writer = DatasetWriter::open(&dir, spec, video)?;
    let patterns: Vec<TestPattern> = (0..cameras).map(|_| TestPattern::new(width, height)).collect();
    let mut frames: Vec<Vec<u8>> = patterns.iter().map(|p| vec![0u8; p.len()]).collect();

    // Paced, as a live recording.
    let mut ep = writer.begin("bench")?;
    let mut ticker = Ticker::new(fps as f64);
    let period_ns = ticker.period_ns();
    let (mut dropped, mut k) = (0usize, 0u64);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        let due = ticker.wait();
        let now = now_ns();
        if now > due + period_ns {
            dropped += ((now - due) / period_ns) as usize;
        }
        for (p, f) in patterns.iter().zip(frames.iter_mut()) {
            p.render(k, f);
        }
        let q: Vec<f32> = (0..14).map(|j| (k as f32 * 0.01 + j as f32).sin()).collect();
        let images: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        ep.add_frame(now, &q, &q, &images)?;
        k += 1;
    }
    let recorded = ep.len();
    let stop = Instant::now();
    let finished = ep.finish()?;
    writer.commit(finished)?;
    let stop_to_saved_s = stop.elapsed().as_secs_f64();
    let bytes_per_minute = dir_bytes(&dir) as f64 / (recorded as f64 / fps as f64 / 60.0);

    // Flat out: how much faster than real time the encoders can go.
    let n = (5 * fps) as u64;
    let mut ep = writer.begin("bench")?;
    let t0 = Instant::now();
    for i in 0..n {
        for (p, f) in patterns.iter().zip(frames.iter_mut()) {
            p.render(i, f);
        }
        let images: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        ep.add_frame(1_000_000_000 + i * period_ns, &[0.0; 14], &[0.0; 14], &images)?;
    }
    let finished = ep.finish()?;
    let encode_s = t0.elapsed().as_secs_f64();
    writer.commit(finished)?;
    let realtime = (n as f64 / fps as f64) / encode_s;
    std::fs::remove_dir_all(&dir).ok();

    let result = RecordResult {
        cameras,
        width,
        height,
        fps,
        seconds: recorded as f64 / fps as f64,
        frames: recorded,
        dropped_frames: dropped,
        encoder_realtime_factor: realtime,
        stop_to_saved_s,
        bytes_per_minute,
        preset: preset.into(),
    };
    if json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        println!(
            "record: {} cameras {}×{} @ {} Hz + 14-D state/action, {:.1} s ({} preset):",
            cameras, height, width, fps, result.seconds, preset
        );
        println!("  dropped frames         {}", result.dropped_frames);
        println!("  encoder speed          {:.2}× real time", result.encoder_realtime_factor);
        println!("  stop → episode saved   {:.3} s", result.stop_to_saved_s);
        println!("  disk                   {:.1} MB per minute", result.bytes_per_minute / 1e6);
    }
    Ok(())
}
