//! `foresight calibrate --setup FILE --arm NAME`: walks the operator through
//! an arm's calibration (zero pose, joint directions, usable range) and
//! stores it under the arm's id, where the arm and leader nodes find it.
//!
//! Each step ends with Enter; `q` quits without saving. Steps read the arm
//! continuously, so the range step sees every position it passed through.

use std::io::BufRead;
use std::path::Path;
use std::sync::mpsc::{self, Receiver};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use foresight_drivers::calibration::Calibration;
use foresight_drivers::can::sim::SimDevice;
use foresight_drivers::can::{piper, DamiaoArm, PiperArm, PiperLeader};
use foresight_drivers::{Arm, JointLimits};
use foresight_runtime::clock::now_ns;
use foresight_runtime::setup::{ArmDriver, LeaderDriver, Setup};

use crate::nodes::can;

/// A joint that moved less than this fraction of its setup range did not move.
const MOVED: f32 = 0.01;
/// Limits stop this fraction of the swept range short of its ends.
const MARGIN: f32 = 0.02;

/// Raw joint readings of whatever is being calibrated.
enum Source {
    Follower(Box<dyn Arm>),
    /// MIT-mode motors answer only commands: poll with limp ones.
    LimpMotors(Box<dyn Arm>),
    Leader(Box<PiperLeader>),
    Servos(Box<crate::nodes::servo::LimpServos>),
}

impl Source {
    fn raw(&mut self) -> Result<Option<Vec<f32>>> {
        match self {
            Source::Follower(arm) => {
                let r = arm.read(now_ns());
                Ok(if arm.fault().is_some() { None } else { Some(r.position) })
            }
            Source::LimpMotors(arm) => {
                arm.command(&vec![0.0; arm.limits().len()]);
                std::thread::sleep(Duration::from_millis(2));
                let r = arm.read(now_ns());
                Ok(if arm.fault().is_some() { None } else { Some(r.position) })
            }
            Source::Leader(l) => Ok(l.next(Duration::from_millis(20)).map_err(anyhow::Error::msg)?.map(|r| r.position)),
            Source::Servos(s) => Ok(s.read()),
        }
    }
}

struct Target {
    id: String,
    limits: JointLimits,
    source: Source,
    _devices: Option<SimDevice>,
    describe: String,
}

fn open(setup: &Setup, name: &str) -> Result<Target> {
    if let Some(s) = crate::nodes::servo::open_for_calibration(setup, name)? {
        let (id, limits, describe) = (s.id.clone(), s.limits.clone(), s.describe.clone());
        return Ok(Target { id, limits, source: Source::Servos(Box::new(s)), _devices: None, describe });
    }
    if let Some(spec) = setup.arm(name) {
        let can_spec =
            spec.can.as_ref().with_context(|| format!("arm `{name}` is not a CAN arm; nothing to calibrate"))?;
        let devices = can::simulate_arm(spec)?;
        let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
        let id = can::arm_id(spec).to_string();
        let raw = Calibration::identity(&id, &limits);
        let settings = can::settings(can_spec);
        let source = match spec.driver {
            ArmDriver::Piper => {
                let mut arm = PiperArm::connect(&settings, raw)?;
                // Limp, so the operator can move it by hand.
                let off = piper::MotorEnable { motor: piper::ALL_MOTORS, enable: false };
                arm.bus().send(&piper::encode(&piper::Message::MotorEnable(off)))?;
                arm.wait_for_feedback(Duration::from_secs(2))?;
                Source::Follower(Box::new(arm))
            }
            ArmDriver::Damiao => {
                Source::LimpMotors(Box::new(DamiaoArm::connect_limp(&settings, can::damiao_joints(spec)?, raw)?))
            }
            ArmDriver::Standin | ArmDriver::Dynamixel | ArmDriver::Feetech => unreachable!("not CAN arms"),
        };
        let describe = format!("arm `{name}` ({:?} on {settings})", spec.driver);
        return Ok(Target { id, limits, source, _devices: devices, describe });
    }
    if let Some(spec) = setup.leader.iter().find(|l| l.name.get_ref() == name) {
        if spec.driver != LeaderDriver::Piper {
            bail!("leader `{name}` is scripted; nothing to calibrate");
        }
        // (Servo leaders were opened above.)
        let devices = can::simulate_leader(spec)?;
        let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
        let id = can::leader_id(spec).to_string();
        let settings = can::settings(spec.can.as_ref().expect("checked by the setup"));
        let leader = PiperLeader::connect(&settings, Calibration::identity(&id, &limits))?;
        let describe = format!("leader `{name}` (Piper on {settings})");
        return Ok(Target { id, limits, source: Source::Leader(Box::new(leader)), _devices: devices, describe });
    }
    bail!("{}: no [[arm]] or [[leader]] named `{name}`", setup.path.display())
}

fn stdin_lines() -> Receiver<Option<String>> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            if tx.send(line.ok()).is_err() {
                return;
            }
        }
        let _ = tx.send(None);
    });
    rx
}

/// Reads the arm until the operator presses Enter; every reading goes to
/// `seen`. Returns the last reading.
fn until_enter(
    target: &mut Target,
    input: &Receiver<Option<String>>,
    step: &str,
    mut seen: impl FnMut(&[f32]),
) -> Result<Vec<f32>> {
    let mut last = None;
    loop {
        if let Some(q) = target.source.raw()? {
            seen(&q);
            last = Some(q);
        }
        match input.try_recv() {
            Ok(Some(line)) if line.trim() == "q" => bail!("calibration quit at the {step} step; nothing saved"),
            Ok(Some(_)) => match last {
                Some(q) => return Ok(q),
                None => eprintln!("  no reading from the arm yet; is it powered and on this bus?"),
            },
            Ok(None) | Err(mpsc::TryRecvError::Disconnected) => {
                bail!("calibration aborted: input ended at the {step} step; nothing saved")
            }
            Err(mpsc::TryRecvError::Empty) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn fmt(v: &[f32]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:+.3}")).collect();
    format!("[{}]", parts.join(", "))
}

pub fn run(setup_path: &Path, name: &str) -> Result<()> {
    let setup = Setup::load(setup_path)?;
    let mut target = open(&setup, name)?;
    let dir = setup.calibration_dir();
    let n = target.limits.len();
    let input = stdin_lines();
    println!("Calibrating {} — arm id `{}`", target.describe, target.id);
    println!(
        "Saves {}. End each step with Enter; `q` quits without saving.\n",
        Calibration::path(&dir, &target.id).display()
    );

    println!("Step 1/3, zero: put every joint at its zero mark, then press Enter.");
    let zero = until_enter(&mut target, &input, "zero", |_| {})?;
    println!("  zero (raw): {}\n", fmt(&zero));

    println!("Step 2/3, directions: move every joint a little in its positive direction, hold it there, press Enter.");
    let moved = until_enter(&mut target, &input, "directions", |_| {})?;
    let range: Vec<f32> = (0..n).map(|j| target.limits.upper[j] - target.limits.lower[j]).collect();
    let mut direction = vec![1.0; n];
    for j in 0..n {
        let d = moved[j] - zero[j];
        if d.abs() >= MOVED * range[j] {
            direction[j] = d.signum();
            println!("  joint {}: {:+}", j + 1, direction[j]);
        } else {
            println!("  joint {}: did not move ({d:+.3}); keeping +1", j + 1);
        }
    }
    println!();

    println!("Step 3/3, range: move every joint through its whole range, then press Enter.");
    let (mut lo, mut hi) = (vec![f32::INFINITY; n], vec![f32::NEG_INFINITY; n]);
    until_enter(&mut target, &input, "range", |q| {
        for j in 0..n {
            let v = direction[j] * (q[j] - zero[j]);
            lo[j] = lo[j].min(v);
            hi[j] = hi[j].max(v);
        }
    })?;
    let mut cal =
        Calibration { arm_id: target.id.clone(), zero_offset: zero.clone(), direction, lower: vec![], upper: vec![] };
    for j in 0..n {
        let span = hi[j] - lo[j];
        if span.is_finite() && span >= 2.0 * MOVED * range[j] {
            cal.lower.push(lo[j] + MARGIN * span);
            cal.upper.push(hi[j] - MARGIN * span);
            println!("  joint {}: [{:+.3}, {:+.3}]", j + 1, cal.lower[j], cal.upper[j]);
        } else {
            // Unswept: the setup's limits, moved into the calibrated frame.
            let ends = [target.limits.lower[j], target.limits.upper[j]].map(|r| cal.direction[j] * (r - zero[j]));
            cal.lower.push(ends[0].min(ends[1]));
            cal.upper.push(ends[0].max(ends[1]));
            println!(
                "  joint {}: not swept; keeping the setup's limits [{:+.3}, {:+.3}]",
                j + 1,
                cal.lower[j],
                cal.upper[j]
            );
        }
    }
    let path = cal.save(&dir)?;
    println!("\nSaved {}", path.display());
    Ok(())
}
