//! The console's side of each follower: operator requests (e-stop, hold,
//! teleop) and the checks on every state a follower publishes.

use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{arm_flags, ArmCommand, ArmState, Mode};

use super::Console;
use crate::operator::{Command, Request};

impl Console {
    pub(super) fn on_operator(&mut self, request: Request) -> anyhow::Result<()> {
        let now = now_ns();
        if self.serving {
            let world = self.setup.world_name().to_string();
            let detail = format!("{:?}: this host serves `{world}`; its operator commands there", request.command);
            self.event(now, "ignored", "", &detail);
            return Ok(());
        }
        match request.command {
            Command::EStop => {
                if self.mode != Mode::EStop {
                    self.estop_at_ns = Some(now);
                    self.followers.iter_mut().for_each(|f| f.estop_acknowledged = false);
                }
                // Both the latched mode and a command flag: either stops the arm.
                self.set_mode(Mode::EStop, &request.source)?;
                for f in &mut self.followers {
                    let mut cmd = ArmCommand::hold();
                    cmd.flags |= arm_flags::ESTOP;
                    f.commands.publish(cmd)?;
                }
            }
            Command::Hold => {
                self.operator_hold = true;
                if self.mode != Mode::EStop {
                    self.set_mode(Mode::Hold, &request.source)?;
                }
            }
            Command::Next | Command::Rerecord | Command::Discard | Command::StopRecording | Command::Task(_) => {
                use foresight_runtime::msg::{recorder_command as rc, RecorderControl};
                let code = match &request.command {
                    Command::Next => RecorderControl::new(rc::NEXT),
                    Command::Rerecord => RecorderControl::new(rc::RERECORD),
                    Command::Discard => RecorderControl::new(rc::DISCARD),
                    Command::Task(text) => RecorderControl::set_task(text),
                    _ => RecorderControl::new(rc::STOP),
                };
                match self.recording.as_mut() {
                    Some(r) => {
                        r.command(code)?;
                        self.event(now, "recorder command", "", &format!("{:?} ({})", request.command, request.source));
                    }
                    None => self.event(now, "ignored", "", &format!("{:?}: this run does not record", request.command)),
                }
            }
            Command::Policy => {
                if self.policy.is_none() {
                    self.event(now, "ignored", "", "policy: this run has no [policy] (or --policy DIR)");
                } else if self.operator.estop_file_present() {
                    let file = self.operator.estop_file().display().to_string();
                    self.event(now, "policy refused", "", &format!("remove {file} first"));
                } else if !self.down.is_empty() || !self.links_down.is_empty() {
                    let down: Vec<&str> = self.down.iter().chain(&self.links_down).map(|s| s.as_str()).collect();
                    self.event(now, "policy refused", "", &format!("down: {}", down.join(", ")));
                } else if self.mode != Mode::Policy {
                    self.operator_hold = false;
                    self.estop_at_ns = None;
                    self.set_mode(Mode::Policy, &request.source)?;
                }
            }
            Command::Teleop => {
                if self.operator.estop_file_present() {
                    let file = self.operator.estop_file().display().to_string();
                    self.event(now, "resume refused", "", &format!("remove {file} first"));
                } else if !self.down.is_empty() {
                    let down: Vec<&str> = self.down.iter().map(|s| s.as_str()).collect();
                    self.event(now, "resume refused", "", &format!("nodes down: {}", down.join(", ")));
                } else if self.mode != Mode::Teleop && !self.pairs.is_empty() {
                    self.operator_hold = false;
                    self.estop_at_ns = None;
                    self.settle_until_ns = now + (self.setup.checks.settle_s * 1e9) as u64;
                    self.set_mode(Mode::Teleop, &request.source)?;
                }
            }
        }
        Ok(())
    }

    pub(super) fn check_follower(&mut self, i: usize, s: &ArmState) {
        let now = now_ns();
        let f = &mut self.followers[i];
        // A measured joint may sit a hair past its limit (a gripper squeezing
        // an object, sensor noise); 0.01 rad (0.6°) is a violation.
        let mut q = s.positions().to_vec();
        if let Some(g) = f.gripper.filter(|&g| g < q.len()) {
            q[g] = f.limits.lower[g];
        }
        if let Some(j) = f.limits.violation(&q, 0.01) {
            let msg = format!(
                "arm `{}` joint {j} at {:.4} rad is outside its limits [{}, {}]",
                f.name,
                s.positions()[j],
                f.limits.lower[j],
                f.limits.upper[j]
            );
            if !self.failures.contains(&msg) {
                self.failures.push(msg);
            }
        }
        if let (Some(at), true, false) = (self.estop_at_ns, s.has(arm_flags::ESTOP), f.estop_acknowledged) {
            f.estop_acknowledged = true;
            let name = f.name.clone();
            let ms = s.header.timestamp_ns.saturating_sub(at) as f64 / 1e6;
            self.event(now, "follower e-stopped", &name, &format!("{ms:.2} ms after the request"));
        }
        self.check_follower_tracking(i, s)
    }

    fn check_follower_tracking(&mut self, i: usize, s: &ArmState) {
        let now = now_ns();
        let f = &mut self.followers[i];
        let holding = s.has(arm_flags::HOLD);
        let fault = s.has(arm_flags::FAULT);
        if fault != f.fault_reported {
            f.fault_reported = fault;
            let name = f.name.clone();
            let what = if fault { "arm fault" } else { "arm fault cleared" };
            self.event(now, what, &name, "see the arm's log for the cause");
            if !fault {
                // Catching up with the leader after a fault is not a tracking error.
                self.settle_until_ns = now + (self.setup.checks.settle_s * 1e9) as u64;
            }
        }
        let f = &mut self.followers[i];
        let past_startup = now > self.opts.start_ns + (self.setup.checks.settle_s * 1e9) as u64;
        if holding && !f.hold_reported && past_startup {
            f.hold_reported = true;
            let name = f.name.clone();
            self.event(now, "follower holds", &name, "");
        } else if !holding {
            f.hold_reported = false;
        }
        let settled = now >= self.settle_until_ns && self.mode == Mode::Teleop && self.down.is_empty();
        for p in self.pairs.iter_mut().filter(|p| p.follower == i) {
            if holding && past_startup {
                p.tracking.held_states += 1;
            }
            p.tracking.clamped_states += u64::from(s.has(arm_flags::CLAMPED));
            p.tracking.fault_states += u64::from(fault);
            if !settled || holding {
                continue;
            }
            let Some(leader) = self.leaders[p.leader].latest else {
                continue;
            };
            let mut want = leader.positions().to_vec();
            if let Some(map) = p.gripper {
                map.apply(&mut want);
            }
            let err = want.iter().zip(s.positions()).map(|(a, b)| (a - b).abs() as f64).fold(0.0, f64::max);
            p.tracking.samples += 1;
            p.error_sum += err;
            p.tracking.max_error_rad = p.tracking.max_error_rad.max(err);
        }
    }
}
