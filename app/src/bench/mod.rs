//! `foresight bench …`: measurements of this machine that the project's
//! targets are stated against.

pub mod bridge;
pub mod bus;
pub mod camera;
pub mod control;
pub mod policy;
pub mod products;
pub mod record;
pub mod servo;
pub mod sim;
pub mod tokenizer;
