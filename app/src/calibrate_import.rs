//! `foresight calibrate --import-lerobot FILE`: an SO-100/SO-101 or Koch
//! calibration made with LeRobot, as this project's calibration of the same
//! arm, so that its owner keeps it.
//!
//! LeRobot's file has, per motor name, `id`, `drive_mode`, `homing_offset`,
//! `range_min` and `range_max` (ticks). Its homing offset already sits in
//! the motor's own register (LeRobot writes it there), so the positions the
//! motor reports include it. LeRobot puts a joint's zero at the middle of
//! its range; here that is `zero_offset`, a drive mode of 1 a direction of
//! −1, and the range ± half its span. Joints are matched by motor id.

use std::path::Path;

use anyhow::{bail, Context, Result};
use foresight_drivers::calibration::Calibration;
use foresight_runtime::setup::Setup;
use serde::Deserialize;

use crate::nodes::can;

#[derive(Debug, Deserialize)]
struct LerobotMotor {
    id: u8,
    #[serde(default)]
    drive_mode: u8,
    range_min: i64,
    range_max: i64,
}

const RAD_PER_TICK: f64 = std::f64::consts::TAU / 4096.0;

pub fn run(setup_path: &Path, name: &str, file: &Path) -> Result<()> {
    let setup = Setup::load(setup_path)?;
    let (id, servos) = if let Some(a) = setup.arm(name) {
        (can::arm_id(a).to_string(), &a.servos)
    } else if let Some(l) = setup.leader.iter().find(|l| l.name.get_ref() == name) {
        (can::leader_id(l).to_string(), &l.servos)
    } else {
        bail!("{}: no [[arm]] or [[leader]] named `{name}`", setup.path.display());
    };
    if servos.is_empty() {
        bail!("`{name}` is not a servo arm; LeRobot calibrations are for Feetech and Dynamixel arms");
    }
    let text = std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    let motors: std::collections::BTreeMap<String, LerobotMotor> = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not a LeRobot calibration (motor name → id, drive_mode, homing_offset, range_min, range_max)",
            file.display()
        )
    })?;
    let mut cal = Calibration { arm_id: id, zero_offset: vec![], direction: vec![], lower: vec![], upper: vec![] };
    for (k, s) in servos.iter().enumerate() {
        let Some((motor, m)) = motors.iter().find(|(_, m)| m.id == s.id) else {
            let ids: Vec<String> = motors.iter().map(|(n, m)| format!("{n} ({})", m.id)).collect();
            bail!("{}: no motor with id {} (joint {k} of `{name}`); it has {}", file.display(), s.id, ids.join(", "));
        };
        if m.range_max <= m.range_min || m.drive_mode > 1 {
            bail!(
                "{}: motor `{motor}`: range_min {} must be below range_max {}, and drive_mode 0 or 1 (is {})",
                file.display(),
                m.range_min,
                m.range_max,
                m.drive_mode
            );
        }
        let mid = (m.range_min + m.range_max) as f64 / 2.0;
        let half = (m.range_max - m.range_min) as f64 / 2.0 * RAD_PER_TICK;
        cal.zero_offset.push(((mid - 2048.0) * RAD_PER_TICK) as f32);
        cal.direction.push(if m.drive_mode == 1 { -1.0 } else { 1.0 });
        cal.lower.push(-half as f32);
        cal.upper.push(half as f32);
        println!("  joint {k} ← `{motor}` (id {}): zero {mid} ticks, ±{half:.3} rad", m.id);
    }
    let path = cal.save(&setup.calibration_dir())?;
    println!("Saved {}", path.display());
    Ok(())
}
