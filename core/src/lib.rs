//! What every Foresight process shares: the messages on the bus, the bus
//! itself (iceoryx2 services under `foresight/<setup>/…`), the setup file and
//! the clock all timestamps are taken from.

// `!(x > 0.0)` is how validation rejects NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod attention;
pub mod blas;
pub mod bus;
pub mod clock;
pub mod conv;
pub mod kinematics;
pub mod msg;
pub mod operator;
pub mod policy;
#[cfg(feature = "python")]
pub mod python;
pub mod robots;
pub mod seeded;
pub mod setup;
pub mod simd;
pub mod stats;
#[cfg(test)]
mod testing;
pub mod tokenizer;
pub mod weights;

pub use msg::{ActionChunk, ArmCommand, ArmState, ControlMode, FrameHeader, ImaginedHeader, Mode, PixelFormat};
