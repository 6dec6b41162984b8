//! The simulated ALOHA world: gym-aloha's bimanual MuJoCo tasks, driven
//! through embedded Python (pyo3), and the scripted operator that produces
//! demonstrations for them the way ACT's scripted policies do.

mod bridge;
pub mod scripted;
mod world;

pub use bridge::SimError;
pub use scripted::{demonstrate, Demonstration};
pub use world::{EndEffectorWorld, JointWorld, JOINTS};

pub use foresight_runtime::setup::AlohaTask;

/// Control steps of one scripted episode (ACT: 400 at 50 Hz).
pub const EPISODE_STEPS: usize = 400;
/// The reward that means success (both tasks score 0–4).
pub const MAX_REWARD: u8 = 4;
