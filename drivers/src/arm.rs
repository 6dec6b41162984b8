//! Arms as the control loop sees them, and the joint-space stand-in arm used
//! until (and beside) the simulated and real ones.

use crate::safety::JointLimits;

/// One measurement of an arm's joints.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmReading {
    pub position: Vec<f32>,
    pub velocity: Vec<f32>,
    pub effort: Vec<f32>,
}

/// A follower arm: takes (already safe) joint targets, reports joint states.
pub trait Arm {
    fn limits(&self) -> &JointLimits;
    /// Sets the position target the arm servoes to.
    fn command(&mut self, target: &[f32]);
    /// Reads the arm at monotonic time `now_ns`.
    fn read(&mut self, now_ns: u64) -> ArmReading;
    /// What is wrong with the arm as of the last read (a device that stopped
    /// answering, a bus error, a fault it reports), if anything.
    fn fault(&self) -> Option<String> {
        None
    }
    /// Traffic counters of the arm's bus, for arms on one.
    fn bus_counters(&self) -> Option<ArmBusCounters> {
        None
    }
    /// Lets the arm go limp: torque off on every motor that still answers
    /// (`on_fault = "torque-off"`). Err names the motors that did not take it.
    fn torque_off(&mut self) -> Result<(), TorqueError> {
        Err(TorqueError::Unsupported)
    }
    /// Torque back on after [`Arm::torque_off`], holding where the arm is
    /// now (the goal is set to the present position first: no jump).
    fn torque_on_here(&mut self) -> Result<(), TorqueError> {
        Err(TorqueError::Unsupported)
    }
}

/// Why torque could not be switched off or on.
#[derive(Debug, thiserror::Error)]
pub enum TorqueError {
    #[error("this arm cannot switch its torque")]
    Unsupported,
    /// The frames that switch every motor did not go out.
    #[error(transparent)]
    Can(#[from] crate::can::CanError),
    /// Motor by motor: each motor that did not take it, and why.
    #[error("{}", join(.0))]
    Servo(Vec<crate::servo::BusError>),
}

fn join(errors: &[crate::servo::BusError]) -> String {
    errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ")
}

/// Traffic counters of an arm's bus, of whichever kind it is.
#[derive(Debug, Clone, serde::Serialize)]
#[serde(untagged)]
pub enum ArmBusCounters {
    Can(crate::can::CounterSnapshot),
    Servo(crate::servo::ServoCounters),
}

/// A joint-space arm that tracks its target with a first-order lag of time
/// constant `tau` and never leaves its joint limits.
#[derive(Debug, Clone)]
pub struct StandinArm {
    limits: JointLimits,
    /// Torque off: it stays where it is and ignores its target.
    limp: bool,
    tau_s: f32,
    position: Vec<f32>,
    velocity: Vec<f32>,
    target: Vec<f32>,
    last_ns: Option<u64>,
}

impl StandinArm {
    pub fn new(limits: JointLimits, initial: Vec<f32>, tau_s: f32) -> Self {
        let mut position = initial;
        limits.clamp(&mut position);
        let velocity = vec![0.0; position.len()];
        Self { velocity, target: position.clone(), position, limits, limp: false, tau_s, last_ns: None }
    }

    fn advance(&mut self, dt: f32) {
        // Exact discretisation of ẋ = (target − x)/τ over dt.
        let alpha = if self.limp { 0.0 } else { 1.0 - (-dt / self.tau_s).exp() };
        for j in 0..self.position.len() {
            let before = self.position[j];
            self.position[j] += alpha * (self.target[j] - before);
            self.velocity[j] = if dt > 0.0 { (self.position[j] - before) / dt } else { 0.0 };
        }
        self.limits.clamp(&mut self.position);
    }
}

impl Arm for StandinArm {
    fn limits(&self) -> &JointLimits {
        &self.limits
    }

    fn command(&mut self, target: &[f32]) {
        let n = self.target.len().min(target.len());
        self.target[..n].copy_from_slice(&target[..n]);
        self.limits.clamp(&mut self.target);
    }

    fn torque_off(&mut self) -> Result<(), TorqueError> {
        self.limp = true;
        Ok(())
    }

    fn torque_on_here(&mut self) -> Result<(), TorqueError> {
        self.limp = false;
        self.target.clone_from(&self.position);
        Ok(())
    }

    fn read(&mut self, now_ns: u64) -> ArmReading {
        if let Some(last) = self.last_ns {
            // Cap dt so a stalled process does not jump the arm.
            let dt = ((now_ns.saturating_sub(last)) as f32 / 1e9).min(0.1);
            self.advance(dt);
        }
        self.last_ns = Some(now_ns);
        ArmReading {
            position: self.position.clone(),
            velocity: self.velocity.clone(),
            effort: vec![0.0; self.position.len()],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm() -> StandinArm {
        StandinArm::new(JointLimits::new(vec![-1.0, -2.0], vec![1.0, 2.0]).unwrap(), vec![0.0, 0.0], 0.05)
    }

    #[test]
    fn tracks_a_step_like_a_first_order_lag() {
        let mut a = arm();
        a.read(0);
        a.command(&[0.5, -1.0]);
        // After one time constant a first-order lag covers 1 − e⁻¹ ≈ 63 %.
        let r = a.read(50_000_000);
        assert!((r.position[0] - 0.5 * 0.632).abs() < 1e-3, "{:?}", r.position);
        assert!((r.position[1] + 1.0 * 0.632).abs() < 1e-3);
        assert!(r.velocity[0] > 0.0 && r.velocity[1] < 0.0);
        for k in 3..50 {
            a.read(k * 20_000_000);
        }
        assert!((a.read(1_000_000_000).position[0] - 0.5).abs() < 1e-3);
    }

    #[test]
    fn never_leaves_its_limits() {
        let mut a = arm();
        a.read(0);
        a.command(&[5.0, -5.0]);
        for k in 1..100 {
            let r = a.read(k * 20_000_000);
            assert!(r.position[0] <= 1.0 && r.position[1] >= -2.0);
        }
        assert!((a.read(2_000_000_000).position[0] - 1.0).abs() < 1e-3);
    }
}
