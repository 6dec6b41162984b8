//! Foresight's view of the world outside the process: arms, cameras, the
//! scripted operators that stand in for people, and the safety layer every
//! follower goes through. Nothing here knows about the policy.

// `!(a < b)` is how validation rejects NaN as well as wrong orders.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod arm;
pub mod calibration;
pub mod camera;
pub mod can;
pub mod safety;
pub mod scripted;
pub mod servo;
pub mod sim;

pub use arm::{Arm, ArmReading, StandinArm, TorqueError};
pub use safety::{HoldReason, JointLimits, SafetyGate};
