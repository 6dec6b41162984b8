//! What the CAN arm and leader nodes share: bus settings, calibration and
//! the simulated devices a `can.simulate` setup runs in the node's process.

use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;
use foresight_drivers::calibration::Calibration;
use foresight_drivers::can::damiao::MotorModel;
use foresight_drivers::can::sim::{LeaderMotion, PiperRole, SimDamiao, SimDevice, SimMotor, SimPiper};
use foresight_drivers::can::{CanSettings, DamiaoJoint};
use foresight_drivers::JointLimits;
use foresight_runtime::setup::{ArmDriver, ArmSpec, CanSpec, LeaderSpec, Setup};

pub fn settings(can: &CanSpec) -> CanSettings {
    CanSettings { interface: can.interface.clone(), channel: can.channel.clone(), bitrate: can.bitrate }
}

/// The arm's calibration, or an identity one with the setup's limits when
/// it has not been calibrated yet.
pub fn calibration(setup: &Setup, id: &str, lower: &[f32], upper: &[f32]) -> anyhow::Result<Calibration> {
    let limits = JointLimits::new(lower.to_vec(), upper.to_vec())?;
    let dir = setup.calibration_dir();
    match Calibration::load(&dir, id, limits.len())? {
        Some(c) => {
            tracing::info!("arm id `{id}`: calibration {}", Calibration::path(&dir, id).display());
            Ok(c)
        }
        None => Ok(Calibration::identity(id, &limits)),
    }
}

pub fn arm_id(spec: &ArmSpec) -> &str {
    spec.id.as_deref().unwrap_or(spec.name.get_ref())
}

pub fn leader_id(spec: &LeaderSpec) -> &str {
    spec.id.as_deref().unwrap_or(spec.name.get_ref())
}

pub fn damiao_joints(spec: &ArmSpec) -> anyhow::Result<Vec<DamiaoJoint>> {
    spec.motors
        .iter()
        .map(|m| {
            Ok(DamiaoJoint {
                slave_id: m.slave_id,
                master_id: m.master_id,
                model: MotorModel::parse(&m.model)?,
                kp: m.kp,
                kd: m.kd,
            })
        })
        .collect()
}

/// Starts the simulated follower devices of `spec`'s bus, if it has any.
pub fn simulate_arm(spec: &ArmSpec) -> anyhow::Result<Option<SimDevice>> {
    let Some(can) = spec.can.as_ref().filter(|c| c.simulate) else { return Ok(None) };
    let limits = JointLimits::new(spec.lower.clone(), spec.upper.clone())?;
    let initial = spec.initial.clone().unwrap_or_else(|| limits.middle());
    let device = match spec.driver {
        ArmDriver::Piper => {
            let mut q = [0f32; 7];
            q.copy_from_slice(&initial[..7]);
            SimPiper::spawn(&settings(can), PiperRole::Follower, q)?
        }
        ArmDriver::Damiao => {
            let motors = damiao_joints(spec)?
                .iter()
                .zip(&initial)
                .map(|(j, &q)| SimMotor {
                    slave_id: j.slave_id,
                    master_id: j.master_id,
                    model: j.model,
                    initial: q,
                    ranges: None,
                })
                .collect();
            SimDamiao::spawn(&settings(can), motors)?
        }
        ArmDriver::Standin | ArmDriver::Dynamixel | ArmDriver::Feetech => return Ok(None),
    };
    tracing::info!("simulated {:?} devices on {}", spec.driver, settings(can));
    if let Some([start, length]) = can.simulate_dropout_s {
        let faults = device.faults().clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs_f64(start.max(0.0)));
            tracing::warn!("simulated devices go silent for {length} s (simulate_dropout_s)");
            faults.silent.store(true, Ordering::SeqCst);
            std::thread::sleep(Duration::from_secs_f64(length.max(0.0)));
            faults.silent.store(false, Ordering::SeqCst);
        });
    }
    Ok(Some(device))
}

/// Starts the simulated Piper a leader reads, moved by a scripted operator.
pub fn simulate_leader(spec: &LeaderSpec) -> anyhow::Result<Option<SimDevice>> {
    let Some(can) = spec.can.as_ref().filter(|c| c.simulate) else { return Ok(None) };
    let motion = LeaderMotion { period_s: spec.period_s as f64, amplitude: spec.amplitude as f64 };
    let device = SimPiper::spawn(&settings(can), PiperRole::Leader(motion), [0.0; 7])
        .with_context(|| format!("leader `{}`: simulated Piper", spec.name.get_ref()))?;
    Ok(Some(device))
}
