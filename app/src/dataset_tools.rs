//! `foresight dataset …`: look at and check recorded datasets.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;
use foresight_data::v3;
use serde_json::json;

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// What a dataset holds: episodes, frames, fps, features, tasks.
    Info {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Convert ACT/ALOHA HDF5 episodes (a folder of episode_N.hdf5) to a
    /// LeRobotDataset v3.0 (created, or appended to).
    Convert {
        /// The folder of HDF5 episodes.
        #[arg(long = "from")]
        from: PathBuf,
        /// The v3 dataset to write.
        #[arg(long = "to")]
        to: PathBuf,
        /// The episodes' frame rate (HDF5 files carry no timestamps).
        #[arg(long, default_value_t = 50)]
        fps: u32,
        #[arg(long, default_value = "converted from ACT HDF5")]
        task: String,
        #[arg(long, default_value = "aloha")]
        robot_type: String,
    },
    /// Export one episode to a rerun recording (.rrd): images, state and
    /// action on the episode's timeline.
    Rrd {
        dir: PathBuf,
        #[arg(long)]
        episode: usize,
        #[arg(long)]
        out: PathBuf,
        /// Also log what this policy imagines (`policy/imagined`) beside the
        /// real future frames (`policy/real_future`) and their PSNR.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// The tokenizer that decodes the imagined codes (default: `<policy>/tokenizer`).
        #[arg(long, requires = "policy")]
        tokenizer: Option<PathBuf>,
        /// Imagine at every N-th frame.
        #[arg(long, default_value_t = 25)]
        imagine_every: usize,
    },
    /// Check a dataset (schema, counts, index continuity, video frames and
    /// times); with --repair, remove what a crash left. Exit 1 when a
    /// problem remains.
    Verify {
        dir: PathBuf,
        #[arg(long)]
        repair: bool,
        #[arg(long)]
        json: bool,
    },
}

/// Runs the command; false when `verify` found problems it did not repair.
pub fn run(cmd: &DatasetCommand) -> Result<bool> {
    match cmd {
        DatasetCommand::Info { dir, json } => {
            let ds = v3::Dataset::open(dir)?;
            let info = ds.info();
            let episodes: Vec<_> = (0..ds.len())
                .map(|k| {
                    let e = ds.episode_info(k).expect("in range");
                    json!({
                        "index": k,
                        "frames": e.length,
                        "tasks": e.tasks,
                        "seconds": e.length as f64 / ds.fps() as f64,
                        "off_period_frames": e.off_period_frames,
                        "max_period_error_ms": e.max_period_error_s * 1e3,
                        "stale_camera_frames": e.stale_camera_frames,
                        "sim_seed": e.sim_seed,
                    })
                })
                .collect();
            let features: Vec<String> =
                info["features"].as_object().map(|f| f.keys().cloned().collect()).unwrap_or_default();
            let summary = json!({
                "dir": dir.display().to_string(),
                "codebase_version": info["codebase_version"],
                "robot_type": info["robot_type"],
                "fps": ds.fps(),
                "episodes": ds.len(),
                "frames": ds.total_frames(),
                "tasks": ds.tasks(),
                "cameras": ds.video_keys(),
                "features": features,
                "per_episode": episodes,
            });
            if *json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "{} ({}, {})",
                    dir.display(),
                    info["codebase_version"].as_str().unwrap_or("?"),
                    info["robot_type"].as_str().unwrap_or("?")
                );
                println!(
                    "  {} episodes, {} frames at {} fps ({:.1} min)",
                    ds.len(),
                    ds.total_frames(),
                    ds.fps(),
                    ds.total_frames() as f64 / ds.fps() as f64 / 60.0
                );
                println!("  cameras: {}", ds.video_keys().join(", "));
                println!("  tasks:   {}", ds.tasks().join(" | "));
                for e in &episodes {
                    let seed = e["sim_seed"].as_i64().map(|s| format!("  sim seed {s}")).unwrap_or_default();
                    let stale = match e["stale_camera_frames"].as_i64() {
                        Some(n) if n > 0 => format!("  {n} rows with a stalled camera's frame"),
                        _ => String::new(),
                    };
                    println!(
                        "  episode {:>4}: {:>6} frames {:>7.2} s  off-period {:>3}  max period error {:.1} ms{stale}{seed}",
                        e["index"],
                        e["frames"],
                        e["seconds"].as_f64().unwrap_or(0.0),
                        e["off_period_frames"],
                        e["max_period_error_ms"].as_f64().unwrap_or(0.0)
                    );
                }
            }
            Ok(true)
        }
        DatasetCommand::Convert { from, to, fps, task, robot_type } => {
            let src = foresight_data::hdf5::ActEpisodes::open(from, *fps, task)?;
            let n = foresight_data::hdf5::convert_to_v3(&src, to, robot_type, Default::default())?;
            let report = v3::verify(to, false)?;
            println!(
                "{n} episodes from {} into {}: {} episodes, {} frames",
                from.display(),
                to.display(),
                report.episodes,
                report.frames
            );
            Ok(report.ok)
        }
        DatasetCommand::Rrd { dir, episode, out, policy, tokenizer, imagine_every } => {
            use foresight_data::EpisodeSource;
            let ds = v3::Dataset::open(dir)?;
            let e = ds.episode(*episode, true)?;
            let mut log =
                crate::rrd::RrdLog::create(out, &format!("{} episode {episode}", dir.display()), 0, f64::INFINITY)?;
            for i in 0..e.len() {
                let t_ns = (e.timestamps[i] * 1e9) as u64;
                log.joints("state", t_ns, &e.states[i])?;
                log.joints("action", t_ns, &e.actions[i])?;
                for c in &e.images {
                    log.image(&c.camera, t_ns, c.width, c.height, &c.frames[i])?;
                }
            }
            if let Some(p) = policy {
                let tok = tokenizer.clone().unwrap_or_else(|| p.join("tokenizer"));
                let psnr = crate::imagination::replay(&log, &e, p, &tok, (*imagine_every).max(1))?;
                println!("imagined vs real future frames: mean PSNR {psnr:.2} dB");
            }
            log.event(0, &format!("episode {episode}: {}", e.task))?;
            log.finish()?;
            println!("episode {episode} ({} frames) → {}", e.len(), out.display());
            Ok(true)
        }
        DatasetCommand::Verify { dir, repair, json } => {
            let report = v3::verify(dir, *repair)?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                for r in &report.repaired {
                    println!("repaired: {r}");
                }
                for p in &report.problems {
                    println!("problem:  {p}");
                }
                println!(
                    "{}: {} episodes, {} frames: {}",
                    dir.display(),
                    report.episodes,
                    report.frames,
                    if report.ok { "ok" } else { "NOT ok" }
                );
            }
            Ok(report.ok)
        }
    }
}
