//! The buses a setup's arms are on, and the motors on them: serial servo
//! chains, CAN buses, Damiao motors, a Piper's MIT gains.

use serde::Deserialize;

/// A serial servo bus: one port, every motor of one arm on it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoBusSpec {
    /// `/dev/ttyUSB0`, `/dev/serial/by-id/…`; ignored with `simulate`.
    #[serde(default)]
    pub port: String,
    #[serde(default = "default_servo_baud")]
    pub baud: u32,
    /// A simulated chain of the listed motors behind a pseudo-terminal, in
    /// the node's process: the driver speaks the real protocol to it.
    #[serde(default)]
    pub simulate: bool,
    /// Fixed part of a reply's deadline beyond its bytes' time on the wire,
    /// ms; see [`ServoBusSpec::reply_timeout_ms`].
    #[serde(default, rename = "reply_timeout_ms")]
    pub reply_timeout: Option<f64>,
    /// A simulated motor (`simulate_dropout_id`, else the last) stops
    /// answering for `[start_s, length_s]` after the node starts: rehearses
    /// an unplugged cable.
    #[serde(default)]
    pub simulate_dropout_s: Option<[f64; 2]>,
    #[serde(default)]
    pub simulate_dropout_id: Option<u8>,
}

fn default_servo_baud() -> u32 {
    1_000_000
}

impl ServoBusSpec {
    /// The reply deadline's fixed part, ms: the setup's, else 10 on a real
    /// port and 30 for a simulated chain, a thread that shares the CPU with
    /// everything else, where a scheduler delay past 10 ms is no fault of
    /// the motors (seen on a loaded 2-core machine).
    pub fn reply_timeout_ms(&self) -> f64 {
        self.reply_timeout.unwrap_or(if self.simulate { 30.0 } else { 10.0 })
    }
}

/// One servo of an arm, in joint order.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoMotorSpec {
    pub id: u8,
    /// `XM430-W350`, `XM540-W270`, `XL330-M288`, `XL430-W250`, `STS3215`, …
    pub model: String,
    /// Dynamixel: current-based position mode with this current limit
    /// (raw units), as ALOHA's follower grippers use.
    #[serde(default)]
    pub current_limit: Option<u16>,
}

/// Which CAN bus a device is on (python-can's names).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanSpec {
    /// `virtual` (native, inside one process), or a python-can interface:
    /// `socketcan`, `slcan`, `pcan`, `gs_usb`, `kvaser`, … (`python-can:`
    /// in front forces python-can: `python-can:virtual` is python-can's own).
    pub interface: String,
    pub channel: String,
    #[serde(default)]
    pub bitrate: Option<u32>,
    /// Run simulated devices on this bus inside the node's process (only
    /// with a `virtual` interface, which does not cross processes).
    #[serde(default)]
    pub simulate: bool,
    /// Simulated devices go silent for `[start_s, length_s]` after the node
    /// starts: rehearses a motor that stops answering.
    #[serde(default)]
    pub simulate_dropout_s: Option<[f64; 2]>,
}

/// One Damiao motor of an arm.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DamiaoMotorSpec {
    /// The id commands go to.
    pub slave_id: u32,
    /// The id replies come back on.
    pub master_id: u32,
    /// DM4310, DM4340, DM8009, …
    pub model: String,
    /// MIT stiffness (0–500) and damping (0–5).
    #[serde(default = "default_kp")]
    pub kp: f32,
    #[serde(default = "default_kd")]
    pub kd: f32,
}

/// A Piper follower's MIT gains, J1…J6: six values, or one for every joint.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiperMitSpec {
    /// Stiffness, N·m/rad (0–500 on the wire).
    pub kp: Vec<f32>,
    /// Damping, N·m·s/rad (0–5).
    pub kd: Vec<f32>,
}

impl PiperMitSpec {
    /// Per joint, a single value repeated; None when a list has neither 1 nor 6 entries.
    pub fn gains(&self) -> Option<([f32; 6], [f32; 6])> {
        let six = |v: &[f32]| match v.len() {
            1 => Some([v[0]; 6]),
            6 => v.try_into().ok(),
            _ => None,
        };
        Some((six(&self.kp)?, six(&self.kd)?))
    }
}

fn default_kp() -> f32 {
    30.0
}
fn default_kd() -> f32 {
    1.0
}
