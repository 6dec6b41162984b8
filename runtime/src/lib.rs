//! What every Foresight process shares: the messages on the bus, the bus
//! itself (iceoryx2 services under `foresight/<setup>/…`), the setup file,
//! the clock all timestamps are taken from, and how action chunks become
//! commands. No machine learning here: an arm or camera process links this,
//! not the policy core (`foresight-core`).

// `!(x > 0.0)` is how validation rejects NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod bridge_status;
pub mod bus;
pub mod chunk_scheduler;
pub mod clock;
pub mod episode_phases;
pub mod execution;
pub mod kinematics;
pub mod local_port;
pub mod msg;
pub mod operator;
#[cfg(feature = "python")]
pub mod python;
pub mod restarts;
pub mod robots;
pub mod setup;
pub mod stats;

pub use msg::{ActionChunk, ArmCommand, ArmState, ControlMode, FrameHeader, ImaginedHeader, Mode, PixelFormat};
