//! `foresight can …`: tools for an operator debugging a bus.
//!
//! - `decode`: frames in candump notation (`2A5#0001ADB0FFFEA070`, as
//!   arguments or one per line on stdin; `candump` and `candump -L` lines
//!   work too) → the protocol's fields.
//! - `encode`: a message and its fields → frames in the same notation.
//! - `dump`: live traffic of a setup's arm, decoded, candump-like.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::Path;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Subcommand, ValueEnum};
use foresight_drivers::can::damiao::{self, Control, MitCommand, MotorModel};
use foresight_drivers::can::{damiao_registers, piper, CanBus, CanEvent, CanFrame, DecodeError};
use foresight_runtime::clock::now_ns;
use foresight_runtime::setup::{ArmDriver, LeaderDriver, Setup};
use serde_json::{json, Map, Value};

use crate::{nodes, signals};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Protocol {
    Piper,
    Damiao,
}

#[derive(Subcommand, Debug)]
pub enum CanCommand {
    /// Frames (ID#HEX) → decoded fields; reads stdin when no frame is given.
    Decode {
        #[arg(long, value_enum)]
        protocol: Protocol,
        /// Damiao motor model (its MIT ranges).
        #[arg(long, default_value = "DM4310")]
        model: String,
        /// One JSON object per frame.
        #[arg(long)]
        json: bool,
        frames: Vec<String>,
    },
    /// A message and FIELD=VALUE pairs → frames (ID#HEX).
    ///
    /// Piper messages: status, joint-feedback, gripper-feedback, high-speed,
    /// low-speed, end-pose, motion-ctrl1, motion-ctrl2, joint-control, gripper-control,
    /// linkage-config, motor-enable, and `joints positions_rad=[6 values]`
    /// (three joint-control frames). Damiao: mit (slave_id q dq kp kd tau),
    /// enable, disable, set-zero, clear-error (slave_id).
    Encode {
        #[arg(long, value_enum)]
        protocol: Protocol,
        #[arg(long, default_value = "DM4310")]
        model: String,
        message: String,
        fields: Vec<String>,
    },
    /// Live traffic of an arm or leader of a setup, decoded.
    Dump {
        #[arg(long)]
        setup: std::path::PathBuf,
        #[arg(long)]
        arm: String,
        #[arg(long)]
        json: bool,
        /// Stop after this many seconds (default: Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
}

pub fn run(cmd: &CanCommand) -> Result<()> {
    match cmd {
        CanCommand::Decode { protocol, model, json, frames } => {
            let model = MotorModel::parse(model)?;
            let print = |line: &str| -> Result<()> {
                let Some(frame) = frame_of_line(line)? else { return Ok(()) };
                println!("{}", render(&frame, &decode(*protocol, model, &frame), *json));
                Ok(())
            };
            if frames.is_empty() {
                for line in std::io::stdin().lock().lines() {
                    print(&line?)?;
                }
            } else {
                frames.iter().try_for_each(|f| print(f))?;
            }
            Ok(())
        }
        CanCommand::Encode { protocol, model, message, fields } => {
            let model = MotorModel::parse(model)?;
            for frame in encode(*protocol, model, message, fields)? {
                println!("{frame}");
            }
            Ok(())
        }
        CanCommand::Dump { setup, arm, json, seconds } => dump(setup, arm, *json, *seconds),
    }
}

/// A frame from one line of `candump -L` (`(t) can0 123#…`), plain
/// `123#…`, or `candump`'s default `can0  123   [2]  01 02`.
pub fn frame_of_line(line: &str) -> Result<Option<CanFrame>> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return Ok(None);
    }
    if let Some(token) = line.split_whitespace().find(|t| t.contains('#')) {
        return Ok(Some(CanFrame::parse(token)?));
    }
    let words: Vec<&str> = line.split_whitespace().collect();
    if let Some(k) = words.iter().position(|w| w.starts_with('[') && w.ends_with(']')) {
        if k >= 1 {
            let hex: String = words[k + 1..].concat();
            return Ok(Some(CanFrame::parse(&format!("{}#{hex}", words[k - 1]))?));
        }
    }
    bail!("`{line}`: not a frame (expected ID#HEX, e.g. 2A5#0001ADB0FFFEA070)")
}

fn object(v: impl serde::Serialize) -> Map<String, Value> {
    match serde_json::to_value(v) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    }
}

/// The decoded fields of a frame, `message` naming what it is.
pub fn decode(protocol: Protocol, model: MotorModel, frame: &CanFrame) -> Result<Map<String, Value>, DecodeError> {
    match protocol {
        Protocol::Piper => piper::decode(frame).map(object),
        Protocol::Damiao => {
            DecodeError::check_data_frame(frame)?;
            if let Some(c) = Control::from_frame(frame) {
                let mut m = Map::new();
                m.insert("message".into(), serde_json::to_value(c).unwrap_or(Value::Null));
                m.insert("slave_id".into(), json!(frame.id));
                return Ok(m);
            }
            if frame.id == damiao_registers::MANAGEMENT_ID {
                return damiao_registers::decode(frame).map(object);
            }
            if let Some(r) = damiao_registers::register_reply(frame) {
                let mut m = object(r);
                m.insert("message".into(), json!("register-reply"));
                m.insert("master_id".into(), json!(frame.id));
                m.insert("name".into(), json!(damiao_registers::register_name(r.register)));
                return Ok(m);
            }
            // The usual wiring: replies on master ids 0x10 above the slave ids.
            if frame.id >= 0x10 {
                let mut m = object(damiao::decode_reply(model, frame)?);
                m.insert("message".into(), json!("reply"));
                m.insert("master_id".into(), json!(frame.id));
                Ok(m)
            } else {
                let mut m = object(damiao::decode_mit(model, frame)?);
                m.insert("message".into(), json!("mit"));
                m.insert("slave_id".into(), json!(frame.id));
                Ok(m)
            }
        }
    }
}

fn render(frame: &CanFrame, decoded: &Result<Map<String, Value>, DecodeError>, as_json: bool) -> String {
    match (decoded, as_json) {
        (Ok(m), true) => {
            let mut out = Map::new();
            out.insert("frame".into(), json!(frame.to_string()));
            out.extend(m.clone());
            Value::Object(out).to_string()
        }
        (Err(e), true) => json!({"frame": frame.to_string(), "error": e.to_string()}).to_string(),
        (Ok(m), false) => {
            let name = m.get("message").and_then(Value::as_str).unwrap_or("?");
            let fields: Vec<String> =
                m.iter().filter(|(k, _)| *k != "message").map(|(k, v)| format!("{k}={v}")).collect();
            format!("{:<22} {:<17} {}", frame.to_string(), name, fields.join(" "))
        }
        (Err(e), false) => format!("{:<22} {:<17} {e}", frame.to_string(), "error"),
    }
}

/// `FIELD=VALUE` → JSON: numbers, arrays and booleans as JSON, `0x…` as
/// hex integers, anything else as a string.
fn field_value(text: &str) -> Value {
    if let Some(hex) = text.strip_prefix("0x").or_else(|| text.strip_prefix("0X")) {
        if let Ok(n) = u64::from_str_radix(hex, 16) {
            return json!(n);
        }
    }
    serde_json::from_str(text).unwrap_or_else(|_| Value::String(text.to_string()))
}

fn fields_object(message: &str, fields: &[String]) -> Result<Map<String, Value>> {
    let mut m = Map::new();
    m.insert("message".into(), json!(message));
    for f in fields {
        let (k, v) = f.split_once('=').with_context(|| format!("`{f}`: expected FIELD=VALUE"))?;
        m.insert(k.to_string(), field_value(v));
    }
    Ok(m)
}

fn number(m: &Map<String, Value>, key: &str, message: &str) -> Result<f64> {
    match m.get(key) {
        Some(v) => v.as_f64().with_context(|| format!("{message}: `{key}` must be a number, not {v}")),
        None => Ok(0.0),
    }
}

/// A 0x7FF management frame, for the messages that are one.
fn damiao_management(message: &str, slave_id: u64, m: &Map<String, Value>) -> Result<Option<CanFrame>> {
    use damiao_registers::{Management, RegisterValue};
    let slave_id = u16::try_from(slave_id).with_context(|| format!("{message}: slave_id {slave_id} is over 0xFFFF"))?;
    let register = || -> Result<u8> {
        let v = m.get("register").with_context(|| format!("{message}: needs register=N or a name (PMAX, …)"))?;
        let rid = match v {
            Value::String(name) => damiao_registers::register_by_name(name),
            v => v.as_u64().and_then(|n| u8::try_from(n).ok()),
        };
        rid.filter(|r| damiao_registers::register_name(*r).is_some()).with_context(|| {
            let names: Vec<&str> = damiao_registers::REGISTERS.iter().map(|(_, n)| *n).collect();
            format!("{message}: register {v} is not one the motor has ({})", names.join(", "))
        })
    };
    let management = match message {
        "read-register" => Management::ReadRegister { slave_id, register: register()? },
        "write-register" => {
            let register = register()?;
            let v = m.get("value").and_then(Value::as_f64).with_context(|| format!("{message}: needs value=X"))?;
            let value = if damiao_registers::holds_integer(register) {
                if v.fract() != 0.0 || !(0.0..=f64::from(u32::MAX)).contains(&v) {
                    bail!("{message}: register {register} holds an unsigned integer, not {v}");
                }
                RegisterValue::Integer(v as u32)
            } else {
                RegisterValue::Float(v as f32)
            };
            Management::WriteRegister { slave_id, register, value }
        }
        "store" => Management::Store { slave_id },
        "refresh" => Management::Refresh { slave_id },
        _ => return Ok(None),
    };
    Ok(Some(damiao_registers::encode(&management)))
}

pub fn encode(protocol: Protocol, model: MotorModel, message: &str, fields: &[String]) -> Result<Vec<CanFrame>> {
    let m = fields_object(message, fields)?;
    match protocol {
        Protocol::Piper if message == "joints" => {
            let q: Vec<f32> = serde_json::from_value(m.get("positions_rad").cloned().unwrap_or(Value::Null))
                .context("joints: `positions_rad=[j1,j2,j3,j4,j5,j6]` (rad)")?;
            if q.len() != piper::JOINTS {
                bail!("joints: {} positions; a Piper has 6 joints", q.len());
            }
            Ok(piper::joint_frames(true, &q).to_vec())
        }
        Protocol::Piper => {
            let msg: piper::Message =
                serde_json::from_value(Value::Object(m)).with_context(|| format!("`{message}`"))?;
            if let piper::Message::JointControl(p) | piper::Message::JointFeedback(p) = &msg {
                if !matches!(p.first_joint, 1 | 3 | 5) {
                    bail!("{message}: first_joint must be 1, 3 or 5");
                }
            }
            let motor = match &msg {
                piper::Message::HighSpeed(h) => Some(h.motor),
                piper::Message::LowSpeed(l) => Some(l.motor),
                _ => None,
            };
            if motor.is_some_and(|m| !(1..=6).contains(&m)) {
                bail!("{message}: motor must be 1–6");
            }
            if let piper::Message::EndPose(e) = &msg {
                if !(1..=3).contains(&e.pair) {
                    bail!("end-pose: pair must be 1, 2 or 3");
                }
            }
            if let piper::Message::JointMit(j) = &msg {
                if !(1..=6).contains(&j.joint) {
                    bail!("joint-mit: joint must be 1–6");
                }
                let bad = j.out_of_range();
                if !bad.is_empty() {
                    bail!("joint-mit: {} (the vendor's SDK would wrap it into other bits)", bad.join("; "));
                }
            }
            Ok(vec![piper::encode(&msg)])
        }
        Protocol::Damiao => {
            let id =
                m.get("slave_id").and_then(Value::as_u64).with_context(|| format!("{message}: needs slave_id=N"))?;
            if let Some(frame) = damiao_management(message, id, &m)? {
                return Ok(vec![frame]);
            }
            let control = match message {
                "enable" => Some(Control::Enable),
                "disable" => Some(Control::Disable),
                "set-zero" => Some(Control::SetZero),
                "clear-error" => Some(Control::ClearError),
                "mit" => None,
                other => bail!(
                    "unknown Damiao message `{other}` (mit, enable, disable, set-zero, clear-error, read-register, write-register, store, refresh)"
                ),
            };
            if let Some(c) = control {
                return Ok(vec![damiao::control_frame(id as u32, c)]);
            }
            let cmd = MitCommand {
                q: number(&m, "q", message)? as f32,
                dq: number(&m, "dq", message)? as f32,
                kp: number(&m, "kp", message)? as f32,
                kd: number(&m, "kd", message)? as f32,
                tau: number(&m, "tau", message)? as f32,
            };
            if cmd.out_of_range(model) {
                eprintln!("warning: a field is outside the {} ranges; it is saturated on the wire", model.name());
            }
            Ok(vec![damiao::encode_mit(id as u32, model, &cmd)])
        }
    }
}

fn dump(setup_path: &Path, name: &str, as_json: bool, seconds: Option<f64>) -> Result<()> {
    let setup = Setup::load(setup_path)?;
    let (protocol, can, models, devices) = if let Some(arm) = setup.arm(name) {
        let can = arm.can.as_ref().with_context(|| format!("arm `{name}` is not on a CAN bus"))?;
        let protocol = if arm.driver == ArmDriver::Damiao { Protocol::Damiao } else { Protocol::Piper };
        let models: BTreeMap<u32, MotorModel> = nodes::can::damiao_joints(arm)?
            .iter()
            .flat_map(|j| [(j.slave_id, j.model), (j.master_id, j.model)])
            .collect();
        (protocol, can, models, nodes::can::simulate_arm(arm)?)
    } else if let Some(l) = setup.leader.iter().find(|l| l.name.get_ref() == name && l.driver == LeaderDriver::Piper) {
        let can = l.can.as_ref().expect("checked by the setup");
        (Protocol::Piper, can, BTreeMap::new(), nodes::can::simulate_leader(l)?)
    } else {
        bail!("{}: no CAN arm or leader named `{name}`", setup_path.display());
    };
    let settings = nodes::can::settings(can);
    let bus = CanBus::open(&settings)?;
    if devices.is_some() {
        // A simulated leader talks once it is set to teaching input, as the node would.
        let role = piper::LinkageConfig { role: piper::LinkageRole::Leader, ..Default::default() };
        if setup.arm(name).is_none() {
            bus.send(&piper::encode(&piper::Message::LinkageConfig(role)))?;
        }
        eprintln!("dumping {settings} with its simulated devices");
    }
    signals::install();
    let start = now_ns();
    let end = seconds.map(|s| start + (s * 1e9) as u64);
    let mut per_id: BTreeMap<u32, u64> = BTreeMap::new();
    let fallback = MotorModel::DM4310;
    while !signals::stop_requested() && end.is_none_or(|e| now_ns() < e) {
        match bus.recv_timeout(Duration::from_millis(50)) {
            Some(CanEvent::Frame { frame, received_ns }) => {
                *per_id.entry(frame.id).or_default() += 1;
                let model = models.get(&frame.id).copied().unwrap_or(fallback);
                let t = (received_ns.saturating_sub(start)) as f64 / 1e9;
                let decoded = decode(protocol, model, &frame);
                if as_json {
                    let mut v: Value = serde_json::from_str(&render(&frame, &decoded, true))?;
                    v["t_s"] = json!(t);
                    println!("{v}");
                } else {
                    println!("({t:12.6}) {}  {}", settings.channel, render(&frame, &decoded, false));
                }
            }
            Some(CanEvent::BusError(e)) => eprintln!("bus error: {e}"),
            None => {}
        }
    }
    let secs = (now_ns() - start) as f64 / 1e9;
    eprintln!("{:.1} s on {settings}: {}", secs, serde_json::to_string(&bus.counters().snapshot())?);
    for (id, n) in per_id {
        eprintln!("  {id:03X}  {n:8} frames  {:8.1} /s", n as f64 / secs);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candump_lines_of_every_style() {
        let want = CanFrame::parse("2A5#0001ADB0FFFEA070").unwrap();
        for line in [
            "2A5#0001ADB0FFFEA070",
            "(1700000000.123456) can0 2A5#0001ADB0FFFEA070",
            "  can0  2A5   [8]  00 01 AD B0 FF FE A0 70",
        ] {
            assert_eq!(frame_of_line(line).unwrap(), Some(want), "{line}");
        }
        assert_eq!(frame_of_line("  ").unwrap(), None);
        assert!(frame_of_line("hello").is_err());
    }

    #[test]
    fn encode_then_decode_is_the_identity() {
        let m = MotorModel::DM4310;
        let frames =
            encode(Protocol::Piper, m, "joint-control", &["first_joint=3".into(), "positions_rad=[0.5,-0.25]".into()])
                .unwrap();
        let d = decode(Protocol::Piper, m, &frames[0]).unwrap();
        assert_eq!(d["message"], "joint-control");
        assert_eq!(d["first_joint"], 3);
        let frames = encode(
            Protocol::Damiao,
            m,
            "mit",
            &["slave_id=0x01".into(), "kp=100".into(), "kd=2".into(), "q=-0.6".into()],
        )
        .unwrap();
        assert_eq!(frames[0].to_string(), "001#79DA7FF3336667FF");
        let d = decode(Protocol::Damiao, m, &frames[0]).unwrap();
        assert_eq!(d["message"], "mit");
        let frames = encode(Protocol::Damiao, m, "enable", &["slave_id=2".into()]).unwrap();
        assert_eq!(decode(Protocol::Damiao, m, &frames[0]).unwrap()["message"], "enable");
        assert_eq!(encode(Protocol::Piper, m, "joints", &["positions_rad=[0,0,0,0,0,0]".into()]).unwrap().len(), 3);
    }

    #[test]
    fn bad_fields_are_named() {
        let m = MotorModel::DM4310;
        let err = format!("{:#}", encode(Protocol::Piper, m, "motion-ctrl2", &["ctrl_mode=warp".into()]).unwrap_err());
        assert!(err.contains("`warp` is not a CtrlMode"), "{err}");
        let err = format!("{:#}", encode(Protocol::Piper, m, "joints", &["positions_rad=[1,2]".into()]).unwrap_err());
        assert!(err.contains("6 joints"), "{err}");
        let err = format!("{:#}", encode(Protocol::Damiao, m, "mit", &["q=1".into()]).unwrap_err());
        assert!(err.contains("slave_id"), "{err}");
        let err = format!("{:#}", encode(Protocol::Piper, m, "teleport", &[]).unwrap_err());
        assert!(err.contains("teleport"), "{err}");
    }
}
