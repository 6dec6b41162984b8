//! `foresight run`: reads the setup, claims it, clears what a crashed run
//! left, starts one process per node, supervises them, and runs the console
//! (headless) until the duration ends, a signal arrives or a node is lost.

mod cpu;
pub mod lock;
mod supervisor;

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use foresight_runtime::bus::{self, Qos};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::FrameHeader;
use foresight_runtime::setup::Setup;

use crate::console::{self, ConsoleOptions};
use crate::report::Report;
use crate::shared::Shared;
use crate::signals;
use supervisor::{Outcome, Supervisor};

#[derive(Args, Debug)]
pub struct RunArgs {
    /// The setup file (TOML), e.g. assets/setups/standin.toml.
    #[arg(long)]
    pub setup: PathBuf,
    /// No window, even when a display is available.
    #[arg(long)]
    pub headless: bool,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Write the run's JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write a rerun recording (.rrd) of the run here.
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// Simulated setups: play this many episodes (seeds `sim.seed`, +1, …), then stop.
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Record demonstrations into this LeRobotDataset v3.0 directory
    /// (created, or appended to); with `--episodes N`, stop after N.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Drive the followers with this policy checkpoint (starts in policy
    /// mode; `teleop`/`policy` commands switch).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Decode the policy's imagined video codes with this tokenizer checkpoint
    /// (default: the setup's `[policy] tokenizer`, else `<policy>/tokenizer`).
    #[arg(long, requires = "policy")]
    pub tokenizer: Option<PathBuf>,
    /// Operator commands (`[SECONDS] estop|hold|teleop|policy` per line) from this
    /// file, or from stdin with `-`.
    #[arg(long)]
    pub control: Option<PathBuf>,
    /// Save the window as rendered at the end of the run to this PNG (needs the window).
    #[arg(long, conflicts_with = "headless")]
    pub screenshot: Option<PathBuf>,
}

/// Everything that can be checked before any process starts.
fn preflight(setup: &Setup) -> anyhow::Result<()> {
    let mut total = 0u64;
    for c in &setup.camera {
        let bytes = FrameHeader::new(c.width, c.height, foresight_runtime::PixelFormat::Rgb8).payload_len();
        total += Qos::FRAMES.publisher_bytes(bytes);
        if c.depth {
            let bytes = FrameHeader::new(c.width, c.height, foresight_runtime::PixelFormat::Depth16).payload_len();
            total += Qos::FRAMES.publisher_bytes(bytes);
        }
    }
    bus::check_shm_room(&format!("setup `{}` ({} cameras)", setup.name(), setup.camera.len()), total)?;
    check_realsense_serials(setup)?;
    std::env::current_exe().context("cannot find the foresight executable to start nodes")?;
    Ok(())
}

/// Each RealSense named by serial is connected and offers the setup's mode:
/// one line before anything starts, with what is there instead.
fn check_realsense_serials(setup: &Setup) -> anyhow::Result<()> {
    use foresight_runtime::setup::CameraDriver;
    let wanted: Vec<_> =
        setup.camera.iter().filter(|c| c.driver == CameraDriver::Realsense && c.serial.is_some()).collect();
    // A host serving another's world has none of its cameras.
    if wanted.is_empty() || setup.serves_remote_world() {
        return Ok(());
    }
    let at = setup.path.display();
    let connected = foresight_drivers::camera::realsense::list()
        .map_err(|e| anyhow::anyhow!("{at}: a realsense camera needs pyrealsense2: {e}"))?;
    for c in wanted {
        let serial = c.serial.as_deref().expect("filtered");
        foresight_drivers::camera::realsense::find(&connected, serial, c.width, c.height, c.fps)
            .map_err(|e| anyhow::anyhow!("{at}: camera `{}`: {e}", c.name.get_ref()))?;
    }
    Ok(())
}

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    run_with(args, None)
}

/// A run whose report also says what was evaluated (`foresight eval`).
pub fn run_with(args: &RunArgs, eval: Option<crate::report::EvalReport>) -> anyhow::Result<ExitCode> {
    let mut setup = Setup::load(&args.setup)?;
    let control = crate::operator::Control::from_arg(args.control.as_deref())?;
    if args.episodes.is_some() && setup.sim.is_none() && args.record.is_none() {
        anyhow::bail!(
            "--episodes counts simulated or recorded episodes, but {} has no [sim] and there is no --record",
            args.setup.display()
        );
    }
    if let Some(dir) = &args.record {
        if setup.joint_names().is_empty() {
            anyhow::bail!(
                "--record: {} has no follower arms; a LeRobot dataset's rows are the followers' state and action, beside the cameras",
                args.setup.display()
            );
        }
        let dir = std::path::absolute(dir).with_context(|| format!("--record {}", dir.display()))?;
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        setup.record = Some(foresight_runtime::setup::RecordOptions { dir, episodes: args.episodes });
    }
    if let Some(dir) = &args.policy {
        let dir = std::path::absolute(dir).with_context(|| format!("--policy {}", dir.display()))?;
        let spec = setup.policy.get_or_insert_with(|| foresight_runtime::setup::PolicySpec::new(dir.clone()));
        spec.checkpoint = dir;
        spec.start = true;
        // `--policy DIR` runs that checkpoint here, even where the setup's policy is remote.
        spec.remote = None;
        if let Some(t) = &args.tokenizer {
            spec.tokenizer = Some(std::path::absolute(t).with_context(|| format!("--tokenizer {}", t.display()))?);
        }
    }
    if let Some(dir) = setup.policy_tokenizer() {
        foresight_core::tokenizer::checkpoint::read_config(&dir).context("policy tokenizer")?;
    }
    if let Some(dir) = setup.policy_checkpoint() {
        // Checked here so a bad checkpoint fails the run at once, not in a restarting node.
        foresight_core::policy::checkpoint::read_config(&dir).context("policy")?;
    }
    // A window where there is a display (X11; Wayland through Xwayland), unless --headless.
    let display = std::env::var_os("DISPLAY").is_some_and(|d| !d.is_empty());
    let window = !args.headless && display;
    if args.screenshot.is_some() && !window {
        anyhow::bail!("--screenshot needs the window, but DISPLAY is not set (start an X server, e.g. `xvfb-run`)");
    }
    preflight(&setup)?;
    for path in args.report.iter().chain(args.rrd.iter()) {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        }
    }
    let _lock = lock::RunLock::acquire(setup.name())?;
    let removed = bus::remove_stale(setup.name()).context("cannot remove an earlier run's shared memory")?;
    if removed.shm_files > 0 || removed.root_dir {
        tracing::info!(
            "removed {} shared-memory files left by an earlier run of `{}`",
            removed.shm_files,
            setup.name()
        );
    }
    signals::install();
    signals::install_estop();

    let start_ns = now_ns();
    let started = Instant::now();
    let shared = Arc::new(Shared::default());
    let (window_tx, window_rx) = window.then(std::sync::mpsc::channel).unzip();
    let console = console::spawn(
        setup.clone(),
        shared.clone(),
        ConsoleOptions { start_ns, rrd: args.rrd.clone(), episodes: args.episodes, control, window: window_rx },
    )?;
    let mut sup = Supervisor::new(&setup, shared.clone())?;
    let window = match window_tx {
        Some(commands) => Some(spawn_window(&setup, start_ns, &shared, commands, args.screenshot.clone())?),
        None => None,
    };
    let outcome = match sup.start_all() {
        Ok(()) => sup.watch(args.duration.map(Duration::from_secs_f64)),
        Err(e) => Outcome::StartFailed(format!("{e:#}")),
    };
    tracing::info!("stopping: {}", outcome.describe());

    // Order matters: the console puts the followers on hold (the window
    // saves its screenshot and closes), then nodes stop, then the console
    // reports what it saw until the end.
    shared.stop();
    let window = window.map(|w| match w.join() {
        Ok(r) => r,
        Err(_) => Err(anyhow::anyhow!("the window thread panicked")),
    });
    let summary = console.join().map_err(|_| anyhow::anyhow!("the console thread panicked"))?;
    sup.stop_all(Duration::from_secs(3));
    let leftover = bus::remove_stale(setup.name()).context("cannot remove this run's shared memory")?;
    tracing::debug!("removed {} shared-memory files at exit", leftover.shm_files);

    let summary = summary?;
    let mut failures = summary.failures;
    if let Some(f) = outcome.failure() {
        failures.insert(0, f);
    }
    failures.extend(sup.stop_failures());
    let window = match window {
        Some(Ok(w)) => Some(w),
        Some(Err(e)) => {
            failures.push(format!("{e:#}"));
            None
        }
        None => None,
    };
    if let (Some(w), Some(p)) = (&window, &args.screenshot) {
        if w.screenshot.is_none() {
            failures.push(format!("the screenshot {} was not saved (see the log)", p.display()));
        }
    }
    let mut files = std::collections::BTreeMap::new();
    if let Some(p) = &args.report {
        files.insert("report".to_string(), p.display().to_string());
    }
    if let Some(p) = &args.rrd {
        files.insert("rrd".to_string(), p.display().to_string());
    }
    let report = Report {
        ok: failures.is_empty(),
        setup: setup.name().to_string(),
        start_monotonic_ns: start_ns,
        duration_s: started.elapsed().as_secs_f64(),
        failures,
        streams: summary.streams,
        nodes: sup.reports(),
        teleop: summary.teleop,
        eval,
        task: summary.task,
        policy: summary.policy,
        camera_sync: summary.camera_sync,
        bridges: summary.bridges,
        recording: summary.recording.map(|mut r| {
            // What is on disk, which includes the episode the recorder
            // saves while it stops (after the console has reported).
            if let Some(rec) = &setup.record {
                let now = foresight_data::v3::committed_episodes(&rec.dir);
                r.episodes_saved = now.saturating_sub(sup.record_base()) as u32;
            }
            r
        }),
        imagination: summary.imagination,
        window,
        events: summary.events,
        files,
    };
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json + "\n").with_context(|| format!("cannot write the report {}", path.display()))?;
    }
    print_summary(&report);
    Ok(if report.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// The window on a thread of its own; the run ends when it is closed.
fn spawn_window(
    setup: &Setup,
    start_ns: u64,
    shared: &Arc<Shared>,
    commands: std::sync::mpsc::Sender<crate::operator::Command>,
    screenshot: Option<PathBuf>,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<foresight_ui::WindowSummary>>> {
    let opts = foresight_ui::WindowOptions {
        setup: setup.clone(),
        start_ns,
        run: shared.clone(),
        commands,
        screenshot: screenshot.map(|p| std::path::absolute(&p).unwrap_or(p)),
    };
    let shared = shared.clone();
    Ok(std::thread::Builder::new().name("window".into()).spawn(move || {
        let r = foresight_ui::run_window(opts);
        shared.close_window();
        r
    })?)
}

fn print_summary(r: &Report) {
    eprintln!("run `{}`: {} after {:.1} s", r.setup, if r.ok { "ok" } else { "FAILED" }, r.duration_s);
    if let Some(t) = &r.task {
        eprintln!(
            "  task {}: {} of {} episodes succeeded ({:.0} %)",
            t.name,
            t.successes,
            t.episodes,
            100.0 * t.success_rate
        );
    }
    if let (Some(e), Some(p)) = (&r.eval, &r.policy) {
        eprintln!(
            "  policy {} (seeds {}–{}, {}): {} chunks, inference p50 {:.0} ms, p99 {:.0} ms",
            e.policy, e.first_seed, e.last_seed, e.execution, p.chunks, p.inference_ms.p50, p.inference_ms.p99
        );
        if e.seeds_in_training > 0 {
            eprintln!(
                "  {} of these seeds were the policy's training scenes (--on-training-seeds): a diagnostic, not a score",
                e.seeds_in_training
            );
        }
    }
    for (name, s) in &r.streams {
        eprintln!(
            "  {name:<44} {:>6} msgs {:>7.1} Hz  drops {:<3} latency p50 {:>6.0} µs  p99 {:>6.0} µs",
            s.messages, s.rate_hz, s.drops, s.latency_us.p50, s.latency_us.p99
        );
    }
    for (name, b) in &r.bridges {
        eprintln!(
            "  bridge {name} to {}: round trip p50 {:.2} ms, p99 {:.2} ms; clock offset {:+.3} ms; \
             out {:.1} MB, in {:.1} MB; {} stale, {} rejected, {} link loss(es)",
            if b.peer.is_empty() { "no peer (none answered)".to_string() } else { format!("`{}`", b.peer) },
            b.round_trip_us.p50 / 1e3,
            b.round_trip_us.p99 / 1e3,
            b.clock_offset_ms,
            b.bytes_out as f64 / 1e6,
            b.bytes_in as f64 / 1e6,
            b.stale_dropped,
            b.rejected,
            b.downs
        );
    }
    if let Some(c) = &r.camera_sync {
        eprintln!(
            "  cameras {} apart: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} frame sets around `{}`)",
            c.cameras.join(", "),
            c.skew_ms.p50,
            c.skew_ms.p99,
            c.skew_ms.max,
            c.sets,
            c.reference
        );
    }
    if let Some(im) = &r.imagination {
        for h in &im.horizon {
            let db = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
            eprintln!(
                "  imagined +{:.2} s ({} scored): {:.1} dB (ceiling {}, floor {:.1}); moving pixels {} (ceiling {}, floor {})",
                h.seconds_ahead,
                h.count,
                h.imagined_db,
                db(h.ceiling_db),
                h.floor_db,
                db(h.imagined_moving_db),
                db(h.ceiling_moving_db),
                db(h.floor_moving_db)
            );
        }
    }
    for f in &r.failures {
        eprintln!("  failed: {f}");
    }
}
