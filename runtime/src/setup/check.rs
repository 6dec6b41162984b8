//! The checks serde cannot do: names, references, limits.

use toml::Spanned;

use super::{
    line_col, ArmDriver, ArmSpec, CameraDriver, CanSpec, LeaderDriver, ServoBusSpec, ServoMotorSpec, Setup, SetupError,
};
use crate::msg::MAX_JOINTS;

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 32
        && s.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

fn defined(names: Vec<String>) -> String {
    if names.is_empty() {
        "it defines none".into()
    } else {
        format!("defined: {}", names.join(", "))
    }
}

impl Setup {
    pub(super) fn error_at<T>(&self, text: &str, at: &Spanned<T>, message: String) -> SetupError {
        SetupError { path: self.path.clone(), line: Some(line_col(text, at.span().start)), message }
    }

    fn error(&self, message: String) -> SetupError {
        SetupError { path: self.path.clone(), line: None, message }
    }

    pub(super) fn check(&self, text: &str) -> Result<(), SetupError> {
        self.check_names(text)?;
        self.check_bridges(text)?;
        if !(self.control_hz > 0.0 && self.control_hz <= 2000.0) {
            return Err(self.error(format!("control_hz = {} must be in (0, 2000]", self.control_hz)));
        }
        if !(0.0..=60.0).contains(&self.hold_after_restart_s) {
            return Err(self.error(format!("hold_after_restart_s = {} must be in 0–60", self.hold_after_restart_s)));
        }
        for a in &self.arm {
            let n = a.name.get_ref();
            self.check_limits(text, &a.name, &a.lower, &a.upper)?;
            self.check_arm_driver(text, a)?;
            if let Some(init) = &a.initial {
                if init.len() != a.lower.len() {
                    let msg = format!("arm `{n}`: `initial` has {} joints, `lower` has {}", init.len(), a.lower.len());
                    return Err(self.error_at(text, &a.name, msg));
                }
            }
            if !(a.max_step > 0.0) || !(a.time_constant_s > 0.0) || a.watchdog_periods == 0 {
                let msg = format!("arm `{n}`: max_step, time_constant_s and watchdog_periods must be positive");
                return Err(self.error_at(text, &a.name, msg));
            }
        }
        for l in &self.leader {
            let n = l.name.get_ref();
            match l.driver {
                LeaderDriver::Waves => {
                    self.check_limits(text, &l.name, &l.lower, &l.upper)?;
                    if !(0.0..=1.0).contains(&l.amplitude) || !(l.period_s > 0.0) {
                        let msg = format!("leader `{n}`: amplitude must be in 0–1 and period_s positive");
                        return Err(self.error_at(text, &l.name, msg));
                    }
                }
                LeaderDriver::Piper => {
                    self.check_limits(text, &l.name, &l.lower, &l.upper)?;
                    self.check_can(text, &l.name, l.can.as_ref(), "a Piper leader")?;
                }
                LeaderDriver::Dynamixel | LeaderDriver::Feetech => {
                    self.check_limits(text, &l.name, &l.lower, &l.upper)?;
                    self.check_servos(text, &l.name, l.servo.as_ref(), &l.servos, l.lower.len())?;
                }
                LeaderDriver::Scripted => {
                    if l.arms.len() != 2 {
                        let msg = format!(
                            "leader `{n}`: a scripted operator needs `arms = [LEFT, RIGHT]` (two leader arm names)"
                        );
                        return Err(self.error_at(text, &l.name, msg));
                    }
                    if self.sim.is_none() {
                        let msg = format!(
                            "leader `{n}`: a scripted operator plays the sim's task, but the setup has no [sim]"
                        );
                        return Err(self.error_at(text, &l.name, msg));
                    }
                }
            }
        }
        for c in &self.camera {
            if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 || !(c.fps > 0.0) {
                let msg = format!("camera `{}`: width and height must be 1–8192 and fps positive", c.name.get_ref());
                return Err(self.error_at(text, &c.name, msg));
            }
            let n = c.name.get_ref();
            let native = c.driver == CameraDriver::V4l2;
            if !native && (c.pixel_format.is_some() || !c.controls.is_empty()) {
                let msg = format!("camera `{n}`: `pixel_format` and `controls` are for driver = \"v4l2\"");
                return Err(self.error_at(text, &c.name, msg));
            }
            if native {
                if c.source.is_none() {
                    let msg = format!(
                        "camera `{n}`: a v4l2 camera needs `source`, its device (`foresight camera list` shows them)"
                    );
                    return Err(self.error_at(text, &c.name, msg));
                }
                if c.input_format.is_some() || !c.input_options.is_empty() {
                    let msg = format!(
                        "camera `{n}`: `input_format` and `input_options` are FFmpeg's (driver = \"video\"); a v4l2 camera takes `pixel_format`, width, height and fps"
                    );
                    return Err(self.error_at(text, &c.name, msg));
                }
                let device = self.camera_source(c).expect("a source");
                if !std::path::Path::new(&device).exists() {
                    let msg = format!(
                        "camera `{n}`: no device `{device}` (is it plugged in? `foresight camera list` shows the cameras there are)"
                    );
                    return Err(self.error_at(text, &c.name, msg));
                }
            }
            let realsense = c.driver == CameraDriver::Realsense;
            if !realsense && (c.serial.is_some() || c.depth) {
                let msg = format!("camera `{n}`: `serial` and `depth` are for driver = \"realsense\"");
                return Err(self.error_at(text, &c.name, msg));
            }
            if realsense {
                if c.serial.is_some() == c.source.is_some() {
                    let msg = format!(
                        "camera `{n}`: a realsense camera needs `serial` (its serial number: `foresight camera list`) or `source` (a librealsense recording), not both"
                    );
                    return Err(self.error_at(text, &c.name, msg));
                }
                if c.input_format.is_some() || !c.input_options.is_empty() {
                    let msg =
                        format!("camera `{n}`: `input_format` and `input_options` are FFmpeg's (driver = \"video\")");
                    return Err(self.error_at(text, &c.name, msg));
                }
                if let Some(path) = c.source.as_ref().and(self.camera_source(c)) {
                    if !std::path::Path::new(&path).is_file() {
                        let msg = format!(
                            "camera `{n}`: recording `{path}` is not a file (relative paths start at the setup file)"
                        );
                        return Err(self.error_at(text, &c.name, msg));
                    }
                }
                let depth_name = format!("{n}_depth");
                if c.depth && self.camera.iter().any(|o| o.name.get_ref() == &depth_name) {
                    let msg =
                        format!("camera `{n}`: its depth stream is `{depth_name}`, which another camera is named");
                    return Err(self.error_at(text, &c.name, msg));
                }
            }
            if c.driver == CameraDriver::Video {
                let Some(source) = &c.source else {
                    let msg = format!(
                        "camera `{n}`: a video camera needs `source` (a file, a URL, or a device with `input_format`)"
                    );
                    return Err(self.error_at(text, &c.name, msg));
                };
                // A file (no URL scheme, no input format) must be there before anything starts.
                if c.input_format.is_none() && !source.contains("://") {
                    let path = self.camera_source(c).expect("a source");
                    if !std::path::Path::new(&path).is_file() {
                        let msg = format!("camera `{n}`: source `{source}` is not a file ({path}; relative paths start at the setup file)");
                        return Err(self.error_at(text, &c.name, msg));
                    }
                }
            }
        }
        if let Some(sim) = &self.sim {
            if sim.arms.len() != 2 {
                return Err(self.error_at(
                    text,
                    &sim.name,
                    "sim: `arms` names the two follower arms, left then right".into(),
                ));
            }
            if let Some(c) = &sim.camera {
                if c.width == 0 || c.height == 0 || c.width > 2048 || c.height > 2048 || c.every == 0 {
                    let msg = "sim.camera: width and height must be 1–2048 and `every` positive".to_string();
                    return Err(self.error_at(text, &c.name, msg));
                }
            }
            if !(sim.max_step > 0.0) || sim.watchdog_periods == 0 {
                return Err(self.error_at(
                    text,
                    &sim.name,
                    "sim: max_step and watchdog_periods must be positive".into(),
                ));
            }
        }
        self.check_teleop(text)?;
        self.check_recorder(text)?;
        self.check_policy()?;
        if let Some(cams) = &self.rrd.cameras {
            let known: Vec<String> = self.cameras().into_iter().chain(self.depth_streams()).map(|c| c.name).collect();
            for c in cams {
                if !known.contains(c.get_ref()) {
                    let msg = format!(
                        "rrd.cameras names camera `{}`, which the setup does not define ({})",
                        c.get_ref(),
                        defined(known)
                    );
                    return Err(self.error_at(text, c, msg));
                }
            }
        }
        Ok(())
    }

    fn check_policy(&self) -> Result<(), SetupError> {
        let Some(p) = &self.policy else { return Ok(()) };
        match &p.remote {
            None if p.checkpoint.as_os_str().is_empty() => {
                return Err(self
                    .error("[policy] needs `checkpoint` (or `remote = BRIDGE` for a policy on another host)".into()))
            }
            Some(b) => {
                let Some(bridge) = self.bridge.iter().find(|x| x.name.get_ref() == b) else {
                    return Err(
                        self.error(format!("policy.remote names bridge `{b}`, but no [[bridge]] has that name"))
                    );
                };
                if !super::BridgeSpec::topics(self, &bridge.import).iter().any(|t| t == crate::bus::topic::POLICY_CHUNK)
                {
                    return Err(self.error(format!(
                        "policy.remote: bridge `{b}` does not import `policy/chunk`, so the remote policy's chunks never arrive"
                    )));
                }
            }
            None => {}
        }
        if !(p.imagine_hz >= 0.0) || !p.imagine_hz.is_finite() {
            return Err(
                self.error(format!("policy.imagine_hz: {} is not a rate (0 turns imagination off)", p.imagine_hz))
            );
        }
        if p.execute_actions == Some(0) {
            return Err(
                self.error("policy.execute_actions: 0 would never move the arms (absent: the whole chunk)".into())
            );
        }
        if let Some(k) = p.temporal_ensemble.filter(|k| !(*k >= 0.0) || !k.is_finite()) {
            return Err(self.error(format!("policy.temporal_ensemble: {k} is not a weight exponent (ACT uses 0.01)")));
        }
        if let Some(precision) = p.precision.as_deref().filter(|p| !matches!(*p, "f32" | "bf16")) {
            return Err(self.error(format!("policy.precision: `{precision}` is not one of f32, bf16")));
        }
        if p.execute_actions.is_some() && p.temporal_ensemble.is_some() {
            return Err(self.error(
                "policy: execute_actions (open loop) and temporal_ensemble (a chunk every step) exclude each other"
                    .into(),
            ));
        }
        if self.followers().is_empty() {
            return Err(self.error("[policy] needs follower arms to drive ([[arm]] or [sim])".into()));
        }
        if let Some(n) = self.nodes().iter().find(|n| n.name == "policy" && n.kind != super::NodeKind::Policy) {
            return Err(self.error(format!("`{}`: the name `policy` is the policy node's", n.name)));
        }
        Ok(())
    }

    fn check_recorder(&self, text: &str) -> Result<(), SetupError> {
        let r = &self.recorder;
        if r.fps == Some(0) || !(r.episode_s > 0.0) || !(r.reset_s >= 0.0) || r.crf > 51 {
            return Err(self.error("recorder: fps and episode_s must be positive, reset_s at least 0, crf 0–51".into()));
        }
        if let Some(cams) = &r.cameras {
            let known: Vec<String> = self.cameras().into_iter().map(|c| c.name).collect();
            for c in cams {
                if !known.contains(c.get_ref()) {
                    let msg = format!(
                        "recorder.cameras names camera `{}`, which the setup does not define ({})",
                        c.get_ref(),
                        defined(known)
                    );
                    return Err(self.error_at(text, c, msg));
                }
            }
        }
        let nodes = self.nodes();
        if let Some(n) = nodes.iter().find(|n| n.name == "recorder" && n.kind != super::NodeKind::Recorder) {
            let msg = format!("`{}`: the name `recorder` is the recorder node's", n.name);
            return Err(self.error(msg));
        }
        Ok(())
    }

    fn check_can(
        &self,
        text: &str,
        name: &Spanned<String>,
        can: Option<&CanSpec>,
        what: &str,
    ) -> Result<(), SetupError> {
        let n = name.get_ref();
        let Some(can) = can else {
            let msg = format!("`{n}`: {what} needs `can = {{ interface = \"socketcan\", channel = \"can0\" }}`");
            return Err(self.error_at(text, name, msg));
        };
        let in_process = matches!(can.interface.as_str(), "virtual" | "python-can:virtual");
        if can.simulate && !in_process {
            let msg = format!(
                "`{n}`: `can.simulate` runs simulated devices on a `virtual` bus in this process, not on `{}`",
                can.interface
            );
            return Err(self.error_at(text, name, msg));
        }
        if in_process && !can.simulate {
            let msg =
                format!("`{n}`: nothing answers on a `virtual` bus outside this process; set `can.simulate = true`");
            return Err(self.error_at(text, name, msg));
        }
        Ok(())
    }

    fn check_arm_driver(&self, text: &str, a: &ArmSpec) -> Result<(), SetupError> {
        let n = a.name.get_ref();
        if a.mit.is_some() && a.driver != ArmDriver::Piper {
            let msg = format!("arm `{n}`: `mit` is for Piper followers (Damiao motors take `kp`/`kd` each)");
            return Err(self.error_at(text, &a.name, msg));
        }
        match a.driver {
            ArmDriver::Standin => {
                if a.can.is_some() || !a.motors.is_empty() {
                    let msg = format!("arm `{n}`: a stand-in arm has no `can` or `motors`");
                    return Err(self.error_at(text, &a.name, msg));
                }
            }
            ArmDriver::Piper => {
                self.check_can(text, &a.name, a.can.as_ref(), "a Piper arm")?;
                if a.lower.len() != crate::robots::piper::LOWER.len() {
                    let msg =
                        format!("arm `{n}`: a Piper has 7 joints (6 + gripper), the limits give {}", a.lower.len());
                    return Err(self.error_at(text, &a.name, msg));
                }
                if let Some(mit) = &a.mit {
                    let Some((kp, kd)) = mit.gains() else {
                        let msg = format!(
                            "arm `{n}`: `mit.kp` and `mit.kd` take 6 values (J1…J6) or one for all, got {} and {}",
                            mit.kp.len(),
                            mit.kd.len()
                        );
                        return Err(self.error_at(text, &a.name, msg));
                    };
                    let bad = |v: &[f32; 6], hi: f32| v.iter().position(|g| !(0.0..=hi).contains(g));
                    if let Some(j) = bad(&kp, 500.0).or(bad(&kd, 5.0)) {
                        let msg = format!(
                            "arm `{n}`: joint {}: MIT kp must be in 0–500 and kd in 0–5, got kp {} and kd {}",
                            j + 1,
                            kp[j],
                            kd[j]
                        );
                        return Err(self.error_at(text, &a.name, msg));
                    }
                }
            }
            ArmDriver::Dynamixel | ArmDriver::Feetech => {
                self.check_servos(text, &a.name, a.servo.as_ref(), &a.servos, a.lower.len())?;
            }
            ArmDriver::Damiao => {
                self.check_can(text, &a.name, a.can.as_ref(), "a Damiao arm")?;
                if a.motors.len() != a.lower.len() {
                    let msg = format!(
                        "arm `{n}`: {} motors for {} joints (one motor per joint)",
                        a.motors.len(),
                        a.lower.len()
                    );
                    return Err(self.error_at(text, &a.name, msg));
                }
                for m in &a.motors {
                    let models = crate::robots::damiao::MODELS;
                    if !models.iter().any(|k| k.eq_ignore_ascii_case(&m.model)) {
                        let msg =
                            format!("arm `{n}`: unknown Damiao model `{}` (known: {})", m.model, models.join(", "));
                        return Err(self.error_at(text, &a.name, msg));
                    }
                    if !(0.0..=500.0).contains(&m.kp) || !(0.0..=5.0).contains(&m.kd) {
                        let msg = format!("arm `{n}`: motor {:#x}: kp must be in 0–500 and kd in 0–5", m.slave_id);
                        return Err(self.error_at(text, &a.name, msg));
                    }
                }
            }
        }
        Ok(())
    }

    /// A servo arm's bus and motors: one motor per joint, ids unique.
    fn check_servos(
        &self,
        text: &str,
        name: &Spanned<String>,
        servo: Option<&ServoBusSpec>,
        servos: &[ServoMotorSpec],
        joints: usize,
    ) -> Result<(), SetupError> {
        let n = name.get_ref();
        let Some(bus) = servo else {
            let msg =
                format!("`{n}`: a servo arm needs `servo = {{ port = \"/dev/ttyUSB0\" }}` (or `simulate = true`)");
            return Err(self.error_at(text, name, msg));
        };
        if bus.port.is_empty() && !bus.simulate {
            let msg = format!("`{n}`: `servo.port` is empty; name the serial port or set `servo.simulate = true`");
            return Err(self.error_at(text, name, msg));
        }
        if !(bus.reply_timeout_ms() > 0.0) || bus.baud == 0 {
            let msg = format!("`{n}`: `servo.baud` and `servo.reply_timeout_ms` must be positive");
            return Err(self.error_at(text, name, msg));
        }
        if servos.len() != joints {
            let msg =
                format!("`{n}`: {} servos for {joints} joints (one motor per joint, in joint order)", servos.len());
            return Err(self.error_at(text, name, msg));
        }
        for (k, m) in servos.iter().enumerate() {
            if servos[..k].iter().any(|o| o.id == m.id) || m.id >= 0xFD {
                let msg = format!("`{n}`: servo id {} is used twice or reserved (ids are 0–252, one per motor)", m.id);
                return Err(self.error_at(text, name, msg));
            }
        }
        Ok(())
    }

    /// Names become parts of shared-memory names: short, plain and unique.
    fn check_names(&self, text: &str) -> Result<(), SetupError> {
        let mut names: Vec<&Spanned<String>> = vec![&self.name];
        names.extend(self.arm.iter().map(|a| &a.name));
        names.extend(self.leader.iter().map(|a| &a.name));
        names.extend(self.leader.iter().flat_map(|a| a.arms.iter()));
        names.extend(self.camera.iter().map(|c| &c.name));
        if let Some(sim) = &self.sim {
            names.push(&sim.name);
            names.extend(sim.arms.iter());
            names.extend(sim.camera.iter().map(|c| &c.name));
        }
        names.extend(self.bridge.iter().map(|b| &b.name));
        for n in &names {
            if !valid_name(n.get_ref()) {
                let msg = format!(
                    "name `{}` must be 1–32 characters of a-z, 0-9, `_` or `-` (it becomes part of shared-memory names)",
                    n.get_ref()
                );
                return Err(self.error_at(text, n, msg));
            }
        }
        for (i, a) in names.iter().enumerate().skip(1) {
            if names[1..i].iter().any(|b| b.get_ref() == a.get_ref()) {
                return Err(self.error_at(text, a, format!("node name `{}` is used twice", a.get_ref())));
            }
        }
        Ok(())
    }

    fn check_teleop(&self, text: &str) -> Result<(), SetupError> {
        let leaders = self.leader_arms();
        let followers = self.followers();
        for p in &self.teleop {
            let Some(leader) = leaders.iter().find(|l| &l.name == p.leader.get_ref()) else {
                let msg = format!(
                    "teleop.leader names `{}`, but no [[leader]] has that name ({})",
                    p.leader.get_ref(),
                    defined(leaders.iter().map(|l| l.name.clone()).collect())
                );
                return Err(self.error_at(text, &p.leader, msg));
            };
            let Some(follower) = followers.iter().find(|f| &f.name == p.follower.get_ref()) else {
                let msg = format!(
                    "teleop.follower names `{}`, but no [[arm]] has that name ({})",
                    p.follower.get_ref(),
                    defined(followers.iter().map(|f| f.name.clone()).collect())
                );
                return Err(self.error_at(text, &p.follower, msg));
            };
            if leader.joints != follower.lower.len() {
                let msg = format!(
                    "teleop pair `{}` → `{}`: the leader has {} joints, the follower {}",
                    p.leader.get_ref(),
                    p.follower.get_ref(),
                    leader.joints,
                    follower.lower.len()
                );
                return Err(self.error_at(text, &p.leader, msg));
            }
        }
        Ok(())
    }

    fn check_limits(&self, text: &str, name: &Spanned<String>, lower: &[f32], upper: &[f32]) -> Result<(), SetupError> {
        let n = name.get_ref();
        if lower.is_empty() || lower.len() > MAX_JOINTS || lower.len() != upper.len() {
            let msg = format!(
                "`{n}`: `lower` and `upper` need the same number of joints, 1–{MAX_JOINTS} (got {} and {})",
                lower.len(),
                upper.len()
            );
            return Err(self.error_at(text, name, msg));
        }
        if let Some(j) = (0..lower.len()).find(|&j| !(lower[j] < upper[j])) {
            return Err(self.error_at(
                text,
                name,
                format!("`{n}`: joint {j} has lower {} ≥ upper {}", lower[j], upper[j]),
            ));
        }
        Ok(())
    }
}
