//! Node processes: `foresight node KIND --setup FILE --name NAME [options]`,
//! started by the launcher. Each reads the same setup file, joins the run's
//! bus and loops until SIGTERM; what the run's command line adds to the
//! setup (`--record`, `--policy`) arrives as options of `foresight node`.

mod arm;
mod bridge;
pub mod camera;
pub mod can;
mod leader;
pub mod policy;
pub mod recorder;
pub mod servo;
mod sim;

use std::path::PathBuf;

use anyhow::Context;
use clap::builder::PossibleValue;
use clap::{Args, ValueEnum};
use foresight_runtime::bus::Bus;
use foresight_runtime::setup::{NodeKind, Setup};

use crate::{launcher, signals};

/// `foresight node`: one process of a run (the launcher starts these).
#[derive(Args, Debug)]
pub struct NodeArgs {
    pub kind: Kind,
    #[arg(long)]
    pub setup: PathBuf,
    #[arg(long)]
    pub name: String,
    /// Recorder: the dataset directory (`foresight run --record DIR`).
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
    /// Recorder: the episodes the dataset held when the run began.
    #[arg(long, default_value_t = 0)]
    pub record_base: u64,
    /// Recorder: stop once the run has saved this many (`--episodes N`).
    #[arg(long)]
    pub record_episodes: Option<u32>,
    /// Policy: this checkpoint instead of the setup's `[policy] checkpoint`.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Policy: this tokenizer for imagined frames instead of the setup's.
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
}

/// A node kind on the command line.
#[derive(Debug, Clone, Copy)]
pub struct Kind(pub NodeKind);

const KINDS: [Kind; 7] = [
    Kind(NodeKind::Arm),
    Kind(NodeKind::Leader),
    Kind(NodeKind::Camera),
    Kind(NodeKind::Sim),
    Kind(NodeKind::Recorder),
    Kind(NodeKind::Policy),
    Kind(NodeKind::Bridge),
];

impl ValueEnum for Kind {
    fn value_variants<'a>() -> &'a [Self] {
        &KINDS
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.0.as_str()))
    }
}

pub fn run(args: &NodeArgs) -> anyhow::Result<()> {
    let (kind, name) = (args.kind.0, args.name.as_str());
    let setup = Setup::load(&args.setup)?;
    signals::install();
    signals::ignore_estop();
    // Held for the life of the process: the next run waits for it, so two
    // runs' nodes never share a bus.
    let _lock = launcher::lock::NodeLock::acquire(setup.name())?;
    let bus = Bus::open(setup.name(), name).with_context(|| format!("node `{name}`"))?;
    match kind {
        NodeKind::Arm => {
            let spec =
                setup.arm(name).with_context(|| format!("{}: no [[arm]] named `{name}`", setup.path.display()))?;
            arm::run(&bus, &setup, spec)
        }
        NodeKind::Leader => {
            let spec = setup
                .leader(name)
                .with_context(|| format!("{}: no [[leader]] named `{name}`", setup.path.display()))?;
            leader::run(&bus, &setup, spec)
        }
        NodeKind::Sim => {
            let spec =
                setup.sim.as_ref().with_context(|| format!("{}: the setup has no [sim]", setup.path.display()))?;
            sim::run(&bus, &setup, spec)
        }
        NodeKind::Recorder => recorder::run(&bus, &setup, &recorder::Options::from_args(args)?),
        NodeKind::Policy => policy::run(&bus, &setup, args.checkpoint.as_deref(), args.tokenizer.as_deref()),
        NodeKind::Bridge => {
            let spec = setup
                .bridge
                .iter()
                .find(|b| b.name.get_ref() == name)
                .with_context(|| format!("{}: no [[bridge]] named `{name}`", setup.path.display()))?;
            bridge::run(&bus, &setup, spec)
        }
        NodeKind::Camera => {
            let spec = setup
                .camera(name)
                .with_context(|| format!("{}: no [[camera]] named `{name}`", setup.path.display()))?;
            camera::run(&bus, &setup, spec)
        }
    }
}
