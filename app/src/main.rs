//! `foresight`: one binary for the launcher, every node process, the
//! benchmarks and the tools.

mod bench;
mod calibrate;
mod calibrate_import;
mod camera_tools;
mod can_tools;
mod console;
mod dataset_tools;
mod episodes;
mod eval;
mod imagination;
mod launcher;
mod nodes;
mod operator;
mod policy_fit;
mod policy_tools;
mod report;
mod rrd;
mod shared;
mod signals;
mod tokenizer_tools;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use foresight_core::policy::Precision;

#[derive(Parser)]
#[command(name = "foresight", version, about = "A workstation for bimanual robot arms: teleop, recording, policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Start every node of a setup and supervise them.
    Run(launcher::RunArgs),
    /// Run one node process (started by `foresight run`).
    Node(nodes::NodeArgs),
    /// Walk through an arm's calibration (zero, directions, range) and save
    /// it under the arm's id.
    Calibrate {
        #[arg(long)]
        setup: PathBuf,
        #[arg(long)]
        arm: String,
        /// Take a calibration made with LeRobot (SO-100/SO-101, Koch) instead
        /// of walking through one.
        #[arg(long)]
        import_lerobot: Option<PathBuf>,
    },
    /// Datasets: info, verify.
    Dataset {
        #[command(subcommand)]
        which: dataset_tools::DatasetCommand,
    },
    /// Cameras: list what the machine has, preview one of a setup.
    Camera {
        #[command(subcommand)]
        which: camera_tools::CameraCommand,
    },
    /// CAN tools: decode, encode, dump.
    Can {
        #[command(subcommand)]
        which: can_tools::CanCommand,
    },
    /// Benchmarks; `--json` prints machine-readable results.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// A policy's success rate on a simulated task, independent of the
    /// machine's speed (lockstep sim, fresh policy per episode, own seeds).
    Eval(eval::EvalArgs),
    /// Train the policy on a dataset.
    Train(policy_tools::TrainArgs),
    /// Run a policy checkpoint outside a setup.
    Policy {
        #[command(subcommand)]
        which: policy_tools::PolicyCommand,
    },
    /// The video tokenizer: train, eval, encode, decode.
    Tokenizer {
        #[command(subcommand)]
        which: tokenizer_tools::TokenizerCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Camera frames: YUYV and MJPEG conversion at 640×480 and 1280×720, and
    /// four video cameras at 30 fps with the recorder on (drops, CPU per camera).
    Camera {
        #[arg(long)]
        json: bool,
        /// Conversions timed per format and size.
        #[arg(long, default_value_t = 200)]
        runs: usize,
        /// Length of the four-camera run (0: skip it).
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
    },
    /// Crossing to another host over Zenoh (localhost TCP): 480×640 frames raw
    /// and JPEG, action chunks, observation → chunk round trips, and what
    /// their bytes take on a LAN and on Wi-Fi.
    Bridge {
        #[arg(long)]
        json: bool,
        /// Seconds per stream.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// Publish→receive latency of camera-sized slices: iceoryx2 vs a Unix socket.
    Bus {
        #[arg(long)]
        json: bool,
        /// Seconds per transport and size.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Receivers to measure with (default: both).
        #[arg(long, value_enum)]
        receiver: Vec<bench::bus::Receiver>,
    },
    /// Steps per second of the ALOHA sim (with and without rendering) and the
    /// time to make one scripted demonstration.
    Sim {
        #[arg(long)]
        json: bool,
        /// Physics-only steps per measurement (rendered ones: a tenth).
        #[arg(long, default_value_t = 2000)]
        steps: u32,
    },
    /// One arm's sync read + sync write over a simulated serial servo chain
    /// (Dynamixel 2.0, 7 motors; Feetech, 6), beside what the bytes take at
    /// 1 and 3 Mbps.
    Servo {
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 2000)]
        round_trips: usize,
    },
    /// The bimanual leader→follower loop over virtual CAN buses with
    /// simulated Pipers (200 Hz): period jitter, latency, bus load.
    Control {
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// The buses: `virtual` (native) or `python-can:virtual` (python-can's
        /// own, the path hardware adapters take).
        #[arg(long, default_value = "virtual")]
        interface: String,
        /// Two arms of 8 Damiao motors in MIT mode instead, each loop at `--hz`.
        #[arg(long)]
        damiao: bool,
        /// The Damiao loops' rate.
        #[arg(long, default_value_t = 1000.0, requires = "damiao")]
        hz: f64,
    },
    /// Policy latency (predict, imagine, the encoder re-run per step) and training rate.
    Policy {
        #[command(flatten)]
        model: bench::policy::ConfigChoice,
        #[arg(long)]
        json: bool,
        /// Timed runs of predict (imagine: half, re-run encoder: a third).
        #[arg(long, default_value_t = 10)]
        runs: usize,
        #[arg(long, default_value_t = 30)]
        train_steps: usize,
        /// Batch of the training measurement (default: the configuration's, at most 8; 2 at 480×640).
        #[arg(long)]
        train_batch: Option<usize>,
        /// Also time the same network and algorithm in PyTorch with this
        /// Python (torch and torchvision installed; scripts/bench-pytorch.sh
        /// makes one) and print the ratios.
        #[arg(long, value_name = "PYTHON")]
        compare_pytorch: Option<PathBuf>,
        /// Also time predict, imported predict and imagine with the
        /// decoder's products in this precision (bf16: AVX512-BF16), beside f32.
        #[arg(long)]
        precision: Option<Precision>,
    },
    /// GFLOPS of the decoder's products at a policy's shapes on each kernel
    /// this CPU has (BLAS sgemm, packed AVX2, AVX-512 and bf16 tiles), then
    /// of the backbone's convolution products (BLAS, the AVX-512 tile).
    Products {
        #[command(flatten)]
        model: bench::policy::ConfigChoice,
        #[arg(long)]
        json: bool,
        /// Timed runs per kernel and shape.
        #[arg(long, default_value_t = 7)]
        runs: usize,
    },
    /// Video tokenizer: encode/decode latency of 9 frames at 480×640 and
    /// 240×320, training steps per second.
    Tokenizer {
        /// A preset (random weights) …
        #[arg(long, default_value = "small")]
        config: String,
        /// … or a trained checkpoint.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[arg(long, default_value_t = 10)]
        train_steps: usize,
    },
    /// Recording test-pattern cameras into a LeRobotDataset: dropped frames,
    /// encoder speed, stop→saved time, disk use.
    Record {
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        #[arg(long, default_value_t = 4)]
        cameras: usize,
        /// x264 preset.
        #[arg(long, default_value = "ultrafast")]
        preset: String,
    },
    /// The sending side of `bench bus` (started by it).
    #[command(hide = true)]
    BusSender {
        #[arg(long)]
        transport: String,
        #[arg(long)]
        width: u32,
        #[arg(long)]
        height: u32,
        #[arg(long)]
        rate: f64,
        #[arg(long)]
        seconds: f64,
        #[arg(long)]
        setup_name: String,
        #[arg(long)]
        socket: PathBuf,
    },
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("FORESIGHT_LOG")
        // Zenoh's own info lines (its id, every address it listens on) drown the bridge's.
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// candle allocates a fresh buffer for every tensor operation. glibc serves
/// the large ones with mmap and returns them at free, so each of the
/// policy's thousands of operations per chunk faulted in zeroed pages; kept
/// in the heap they are reused (the imported predict: 0.61–0.66 s → 0.49–0.51 s).
fn keep_tensor_buffers() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

fn main() -> ExitCode {
    keep_tensor_buffers();
    let cli = Cli::parse();
    init_logging();
    // Everything but the workstation's own process tree prints and exits.
    if !matches!(cli.command, Command::Run(_) | Command::Eval(_) | Command::Node(_)) {
        signals::default_sigpipe();
    }
    // Policy training splits each batch over the threads itself; candle's
    // own pool of threads would make the parts take turns.
    if matches!(cli.command, Command::Train(_) | Command::Bench { which: BenchCommand::Policy { .. } }) {
        foresight_core::policy::replicas::single_threaded_candle();
    }
    let result = match cli.command {
        Command::Run(args) => launcher::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Node(args) => nodes::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Calibrate { setup, arm, import_lerobot } => match import_lerobot {
            Some(file) => calibrate_import::run(&setup, &arm, &file).map(|()| ExitCode::SUCCESS),
            None => calibrate::run(&setup, &arm).map(|()| ExitCode::SUCCESS),
        },
        Command::Dataset { which } => {
            dataset_tools::run(&which).map(|ok| if ok { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Command::Train(args) => policy_tools::train(&args).map(|()| ExitCode::SUCCESS),
        Command::Tokenizer { which } => tokenizer_tools::run(which).map(|()| ExitCode::SUCCESS),
        Command::Policy { which: policy_tools::PolicyCommand::Predict { checkpoint, input, output, imagine } } => {
            policy_tools::predict(&checkpoint, &input, &output, imagine).map(|()| ExitCode::SUCCESS)
        }
        Command::Policy { which: policy_tools::PolicyCommand::Fit(args) } => {
            policy_fit::run(&args).map(|()| ExitCode::SUCCESS)
        }
        Command::Can { which } => can_tools::run(&which).map(|()| ExitCode::SUCCESS),
        Command::Camera { which } => camera_tools::run(&which).map(|()| ExitCode::SUCCESS),
        Command::Bench { which } => match which {
            BenchCommand::Bus { json, seconds, receiver } => {
                let mut opts = bench::bus::BusBenchOptions { json, seconds, ..Default::default() };
                if !receiver.is_empty() {
                    opts.receivers = receiver;
                }
                bench::bus::run(&opts).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Bridge { json, seconds } => bench::bridge::run(json, seconds).map(|()| ExitCode::SUCCESS),
            BenchCommand::Camera { json, runs, seconds } => {
                bench::camera::run(json, runs, seconds).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Sim { json, steps } => bench::sim::run(json, steps).map(|()| ExitCode::SUCCESS),
            BenchCommand::Servo { json, round_trips } => {
                bench::servo::run(json, round_trips).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Record { json, seconds, cameras, preset } => {
                bench::record::run(json, seconds, cameras, &preset).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Policy { model, json, runs, train_steps, train_batch, compare_pytorch, precision } => {
                let o = bench::policy::PolicyBenchOptions {
                    model,
                    compare_pytorch,
                    precision,
                    json,
                    runs,
                    train_steps,
                    train_batch,
                };
                bench::policy::run(&o).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Products { model, json, runs } => {
                let o = bench::products::ProductsBenchOptions { model, json, runs };
                bench::products::run(&o).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Tokenizer { config, checkpoint, json, runs, train_steps } => {
                let o = bench::tokenizer::TokenizerBenchOptions { config, checkpoint, json, runs, train_steps };
                bench::tokenizer::run(&o).map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::Control { json, seconds, interface, damiao, hz } => {
                let run = if damiao {
                    bench::control::run_damiao(json, seconds, &interface, hz)
                } else {
                    bench::control::run(json, seconds, &interface)
                };
                run.map(|()| ExitCode::SUCCESS)
            }
            BenchCommand::BusSender { transport, width, height, rate, seconds, setup_name, socket } => {
                bench::bus::sender(&transport, width, height, rate, seconds, &setup_name, &socket)
                    .map(|()| ExitCode::SUCCESS)
            }
        },
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            // One line the user can act on; causes follow on the same line.
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
