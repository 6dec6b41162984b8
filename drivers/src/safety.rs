//! The safety layer every follower goes through, whatever drives it:
//! joint limits, a maximum step per command, a watchdog that holds the arm
//! when commands stop, and a latched e-stop.

use foresight_runtime::msg::{arm_flags, ArmCommand, Mode};

/// Limits that cannot be: lists of different lengths, or a joint whose
/// lower limit is not below its upper one.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitsError {
    #[error("limits need as many lower as upper entries (got {lower} and {upper})")]
    Lengths { lower: usize, upper: usize },
    #[error("joint {joint}: lower {lower} is not below upper {upper}")]
    Order { joint: usize, lower: f32, upper: f32 },
}

/// Per-joint position limits, rad.
#[derive(Debug, Clone, PartialEq)]
pub struct JointLimits {
    pub lower: Vec<f32>,
    pub upper: Vec<f32>,
}

impl JointLimits {
    pub fn new(lower: Vec<f32>, upper: Vec<f32>) -> Result<Self, LimitsError> {
        if lower.len() != upper.len() || lower.is_empty() {
            return Err(LimitsError::Lengths { lower: lower.len(), upper: upper.len() });
        }
        if let Some(j) = (0..lower.len()).find(|&j| !(lower[j] < upper[j])) {
            return Err(LimitsError::Order { joint: j, lower: lower[j], upper: upper[j] });
        }
        Ok(Self { lower, upper })
    }

    pub fn len(&self) -> usize {
        self.lower.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lower.is_empty()
    }

    pub fn middle(&self) -> Vec<f32> {
        self.lower.iter().zip(&self.upper).map(|(l, u)| 0.5 * (l + u)).collect()
    }

    /// Clamps `q` into the limits; true when anything changed.
    pub fn clamp(&self, q: &mut [f32]) -> bool {
        let mut changed = false;
        for (j, v) in q.iter_mut().enumerate().take(self.len()) {
            let c =
                if v.is_nan() { 0.5 * (self.lower[j] + self.upper[j]) } else { v.clamp(self.lower[j], self.upper[j]) };
            changed |= c != *v;
            *v = c;
        }
        changed
    }

    /// The first joint outside the limits, by more than `tolerance`.
    pub fn violation(&self, q: &[f32], tolerance: f32) -> Option<usize> {
        (0..self.len().min(q.len())).find(|&j| q[j] < self.lower[j] - tolerance || q[j] > self.upper[j] + tolerance)
    }
}

/// Why the gate holds the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// Not commanded yet since start.
    NoCommand,
    /// Commands stopped for longer than the watchdog allows.
    Watchdog,
    /// A command or the control mode asked to hold.
    Requested,
    /// Emergency stop (latched).
    EStop,
    /// The device reports a fault or stopped answering.
    Fault,
}

/// Turns whatever arrives (commands, mode changes, silence) into the one
/// target the arm may servo to this period.
#[derive(Debug, Clone)]
pub struct SafetyGate {
    limits: JointLimits,
    max_step: f32,
    watchdog_ns: u64,
    last_command_ns: Option<u64>,
    desired: Option<Vec<f32>>,
    target: Option<Vec<f32>>,
    hold_at: Option<Vec<f32>>,
    mode_hold: bool,
    estop: bool,
    fault: bool,
}

/// The gate's decision for one control period.
#[derive(Debug, Clone, PartialEq)]
pub struct GateOutput {
    pub target: Vec<f32>,
    /// [`arm_flags`] bits describing what the gate did.
    pub flags: u32,
    pub hold: Option<HoldReason>,
}

impl SafetyGate {
    pub fn new(limits: JointLimits, max_step: f32, watchdog_ns: u64) -> Self {
        Self {
            limits,
            max_step,
            watchdog_ns,
            last_command_ns: None,
            desired: None,
            target: None,
            hold_at: None,
            mode_hold: false,
            estop: false,
            fault: false,
        }
    }

    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    pub fn estopped(&self) -> bool {
        self.estop
    }

    /// The arm was moved by something other than this gate (a simulator
    /// reset): forget the last target and command, hold where the arm is now
    /// until a fresh command comes. E-stop and requested holds stay.
    pub fn rebase(&mut self) {
        self.last_command_ns = None;
        self.desired = None;
        self.target = None;
        self.hold_at = None;
    }

    /// The device's fault state as of its last reading. While it lasts the
    /// arm holds; when it clears, the arm waits for a fresh command.
    pub fn set_fault(&mut self, fault: bool) {
        if self.fault && !fault {
            self.last_command_ns = None;
            self.desired = None;
        }
        self.fault = fault;
    }

    /// A command from teleop or the policy, received at `now_ns`.
    pub fn on_command(&mut self, cmd: &ArmCommand, now_ns: u64) {
        if cmd.has(arm_flags::ESTOP) {
            self.estop = true;
        }
        self.last_command_ns = Some(now_ns);
        if cmd.has(arm_flags::HOLD) || cmd.joint_count as usize != self.limits.len() {
            self.desired = None;
        } else {
            self.desired = Some(cmd.positions().to_vec());
        }
    }

    /// A control-mode change. E-stop latches; only an explicit teleop or
    /// policy mode clears it.
    pub fn on_mode(&mut self, mode: Mode) {
        match mode {
            Mode::EStop => self.estop = true,
            Mode::Hold => self.mode_hold = true,
            Mode::Teleop | Mode::Policy => {
                self.estop = false;
                self.mode_hold = false;
            }
        }
    }

    /// The target for this period, given the arm's measured position.
    pub fn step(&mut self, now_ns: u64, measured: &[f32]) -> GateOutput {
        let hold = if self.estop {
            Some(HoldReason::EStop)
        } else if self.fault {
            Some(HoldReason::Fault)
        } else if self.mode_hold {
            Some(HoldReason::Requested)
        } else {
            match self.last_command_ns {
                None => Some(HoldReason::NoCommand),
                Some(t) if now_ns.saturating_sub(t) > self.watchdog_ns => Some(HoldReason::Watchdog),
                Some(_) if self.desired.is_none() => Some(HoldReason::Requested),
                Some(_) => None,
            }
        };
        if let Some(reason) = hold {
            // Hold where the arm *is* when the hold begins, not where it was sent.
            let at = self.hold_at.get_or_insert_with(|| {
                let mut q = measured.to_vec();
                self.limits.clamp(&mut q);
                q
            });
            let target = at.clone();
            self.target = Some(target.clone());
            let mut flags = arm_flags::HOLD;
            match reason {
                HoldReason::EStop => flags |= arm_flags::ESTOP,
                HoldReason::Watchdog => flags |= arm_flags::WATCHDOG,
                HoldReason::Fault => flags |= arm_flags::FAULT,
                _ => {}
            }
            return GateOutput { target, flags, hold: Some(reason) };
        }
        self.hold_at = None;
        let mut desired = self.desired.clone().expect("checked above");
        let mut flags = 0;
        if self.limits.clamp(&mut desired) {
            flags |= arm_flags::CLAMPED;
        }
        let previous = self.target.get_or_insert_with(|| measured.to_vec());
        for j in 0..desired.len() {
            let step = desired[j] - previous[j];
            if step.abs() > self.max_step {
                desired[j] = previous[j] + self.max_step * step.signum();
                flags |= arm_flags::CLAMPED;
            }
        }
        self.target = Some(desired.clone());
        GateOutput { target: desired, flags, hold: None }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn gate() -> SafetyGate {
        SafetyGate::new(JointLimits::new(vec![-1.0, -1.0], vec![1.0, 1.0]).unwrap(), 0.1, 60 * MS)
    }

    #[test]
    fn holds_until_the_first_command() {
        let mut g = gate();
        let out = g.step(0, &[0.3, 0.2]);
        assert_eq!(out.hold, Some(HoldReason::NoCommand));
        assert_eq!(out.target, vec![0.3, 0.2]);
    }

    #[test]
    fn clamps_to_limits_and_step() {
        let mut g = gate();
        g.on_command(&ArmCommand::position_target(&[5.0, 0.05]), 0);
        let out = g.step(MS, &[0.0, 0.0]);
        assert_eq!(out.hold, None);
        assert!((out.target[0] - 0.1).abs() < 1e-6, "step-limited: {:?}", out.target);
        assert!((out.target[1] - 0.05).abs() < 1e-6);
        assert_ne!(out.flags & arm_flags::CLAMPED, 0);
        // Ten more periods walk it to the limit, never past.
        for k in 2..20 {
            g.on_command(&ArmCommand::position_target(&[5.0, 0.05]), k * MS);
            let out = g.step(k * MS, &[0.0, 0.0]);
            assert!(out.target[0] <= 1.0);
        }
        assert_eq!(g.step(20 * MS, &[0.0, 0.0]).target[0], 1.0);
    }

    #[test]
    fn watchdog_holds_where_the_arm_is() {
        let mut g = gate();
        g.on_command(&ArmCommand::position_target(&[0.05, 0.0]), 0);
        assert_eq!(g.step(10 * MS, &[0.0, 0.0]).hold, None);
        let out = g.step(100 * MS, &[0.04, 0.01]);
        assert_eq!(out.hold, Some(HoldReason::Watchdog));
        assert_eq!(out.target, vec![0.04, 0.01]);
        assert_ne!(out.flags & arm_flags::WATCHDOG, 0);
        // The hold position stays latched while the arm settles.
        assert_eq!(g.step(120 * MS, &[0.045, 0.0]).target, vec![0.04, 0.01]);
        // Fresh commands release it.
        g.on_command(&ArmCommand::position_target(&[0.05, 0.0]), 130 * MS);
        assert_eq!(g.step(131 * MS, &[0.04, 0.01]).hold, None);
    }

    #[test]
    fn estop_latches_until_a_mode_clears_it() {
        let mut g = gate();
        g.on_command(&ArmCommand::position_target(&[0.5, 0.0]), 0);
        g.on_mode(Mode::EStop);
        let out = g.step(MS, &[0.2, 0.0]);
        assert_eq!(out.hold, Some(HoldReason::EStop));
        assert_ne!(out.flags & arm_flags::ESTOP, 0);
        // Commands alone do not clear an e-stop.
        g.on_command(&ArmCommand::position_target(&[0.5, 0.0]), 2 * MS);
        assert_eq!(g.step(3 * MS, &[0.2, 0.0]).hold, Some(HoldReason::EStop));
        g.on_mode(Mode::Teleop);
        g.on_command(&ArmCommand::position_target(&[0.5, 0.0]), 4 * MS);
        assert_eq!(g.step(5 * MS, &[0.2, 0.0]).hold, None);
    }

    #[test]
    fn rebase_starts_from_where_the_arm_is_and_keeps_the_estop() {
        let mut g = gate();
        g.on_command(&ArmCommand::position_target(&[0.9, 0.0]), 0);
        for k in 1..20 {
            g.on_command(&ArmCommand::position_target(&[0.9, 0.0]), k * MS);
            g.step(k * MS, &[0.9, 0.0]);
        }
        // Teleported back to 0: the old target must not pull the arm.
        g.rebase();
        let out = g.step(21 * MS, &[0.0, 0.0]);
        assert_eq!((out.hold, out.target.clone()), (Some(HoldReason::NoCommand), vec![0.0, 0.0]));
        g.on_command(&ArmCommand::position_target(&[0.05, 0.0]), 22 * MS);
        assert_eq!(g.step(22 * MS, &[0.0, 0.0]).target, vec![0.05, 0.0]);
        g.on_mode(Mode::EStop);
        g.rebase();
        assert_eq!(g.step(23 * MS, &[0.0, 0.0]).hold, Some(HoldReason::EStop));
    }

    #[test]
    fn hold_command_and_nan_are_safe() {
        let mut g = gate();
        g.on_command(&ArmCommand::hold(), 0);
        assert_eq!(g.step(MS, &[0.1, 0.1]).hold, Some(HoldReason::Requested));
        let mut q = [f32::NAN, 3.0];
        assert!(g.limits().clamp(&mut q));
        assert_eq!(q, [0.0, 1.0]);
    }

    #[test]
    fn a_fault_holds_and_needs_a_fresh_command_after() {
        let mut g = gate();
        g.on_command(&ArmCommand::position_target(&[0.05, 0.0]), 0);
        assert_eq!(g.step(MS, &[0.0, 0.0]).hold, None);
        g.set_fault(true);
        let out = g.step(2 * MS, &[0.03, 0.0]);
        assert_eq!((out.hold, out.target.clone()), (Some(HoldReason::Fault), vec![0.03, 0.0]));
        assert_ne!(out.flags & arm_flags::FAULT, 0);
        // Commands during the fault do not move the arm.
        g.on_command(&ArmCommand::position_target(&[0.5, 0.0]), 3 * MS);
        assert_eq!(g.step(3 * MS, &[0.03, 0.0]).hold, Some(HoldReason::Fault));
        // Cleared: still holding until the next command, then step-limited.
        g.set_fault(false);
        assert_eq!(g.step(4 * MS, &[0.03, 0.0]).hold, Some(HoldReason::NoCommand));
        g.on_command(&ArmCommand::position_target(&[0.5, 0.0]), 5 * MS);
        let out = g.step(5 * MS, &[0.03, 0.0]);
        assert_eq!(out.hold, None);
        assert!((out.target[0] - 0.13).abs() < 1e-6, "{:?}", out.target);
    }
}
