//! Node processes: `foresight node KIND --setup FILE --name NAME`. Each
//! reads the same setup file, joins the run's bus and loops until SIGTERM.

mod arm;
mod camera;
pub mod can;
mod leader;
pub mod policy;
pub mod recorder;
pub mod servo;
mod sim;
mod sim_rows;

use std::path::Path;

use anyhow::{bail, Context};
use foresight_core::bus::Bus;
use foresight_core::setup::{NodeKind, Setup};

use crate::{launcher, signals};

pub fn run(kind: &str, setup_path: &Path, name: &str) -> anyhow::Result<()> {
    let Some(kind) = NodeKind::parse(kind) else {
        let kinds: Vec<&str> = NodeKind::ALL.iter().map(|k| k.as_str()).collect();
        bail!("unknown node kind `{kind}`; known kinds: {}", kinds.join(", "));
    };
    let setup = Setup::load(setup_path)?;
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
        NodeKind::Recorder => recorder::run(&bus, &setup),
        NodeKind::Policy => policy::run(&bus, &setup),
        NodeKind::Camera => {
            let spec = setup
                .camera(name)
                .with_context(|| format!("{}: no [[camera]] named `{name}`", setup.path.display()))?;
            camera::run(&bus, &setup, spec)
        }
    }
}
