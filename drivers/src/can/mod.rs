//! CAN arms: a bus handle (a native in-process `virtual` interface, or
//! python-can for adapters), the Piper and Damiao protocols, and simulated
//! devices that answer like the real ones on a `virtual` bus.

mod arms;
mod bus;
pub mod damiao;
mod damiao_arm;
pub mod damiao_registers;
mod frame;
pub mod piper;
mod python_bus;
pub mod sim;
pub mod teleop;
mod virtual_bus;

pub use arms::{LeaderReading, PiperArm, PiperControl, PiperLeader, FEEDBACK_TIMEOUT_NS};
pub use bus::{BusCounters, CanBus, CanError, CanEvent, CanSettings, CounterSnapshot, PYTHON_CAN_PREFIX};
pub use damiao_arm::{DamiaoArm, DamiaoJoint};
pub use frame::CanFrame;

/// Why a frame could not be read as a protocol message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("{id:#05x}: {got} data bytes, expected {expected}")]
    WrongLength { id: u32, expected: u8, got: u8 },
    #[error("{id:#05x}: not an id of this protocol")]
    UnknownId { id: u32 },
    #[error("an error frame (class {class:#x})")]
    ErrorFrame { class: u32 },
    #[error("{id:#05x}: a remote frame")]
    Remote { id: u32 },
    #[error("{id:#05x}: checksum {got:#x}, the frame's bytes give {expected:#x}")]
    Checksum { id: u32, expected: u8, got: u8 },
    #[error("{id:#05x}: command {code:#04x} is not one of this protocol")]
    UnknownCode { id: u32, code: u8 },
}

impl DecodeError {
    /// Checks what every protocol rejects before looking at the id.
    pub fn check_data_frame(frame: &CanFrame) -> Result<(), DecodeError> {
        if frame.error {
            return Err(DecodeError::ErrorFrame { class: frame.id });
        }
        if frame.remote {
            return Err(DecodeError::Remote { id: frame.id });
        }
        Ok(())
    }
}
