//! Serial servo buses: the packet protocols of the motors most hobby and
//! research arms are built from. Dynamixel Protocol 2.0 (ALOHA's ViperX and
//! WidowX, Koch, GELLO) and Feetech SCS/STS (SO-100/SO-101). Each module
//! frames instruction packets and reads status packets; both are checked
//! byte for byte against packets the vendors' SDKs make
//! (`drivers/tests/servo_packets.rs`).

pub mod arm;
pub mod bus;
pub mod dynamixel;
pub mod feetech;
pub mod sim;

pub use arm::{ServoArm, ServoJoint};
pub use bus::{BusError, Protocol, ServoBus, ServoCounters};
pub use sim::{SimMotor, SimulatedChain};

/// A status packet that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PacketError {
    #[error("motor {id}: checksum {got:#06x}, the packet's bytes give {want:#06x}")]
    Checksum { id: u8, want: u16, got: u16 },
    #[error("motor {id}: a packet length of {length} is too short to hold a status")]
    Length { id: u8, length: usize },
    #[error("motor {id}: instruction {instruction:#04x} where a status (reply) was expected")]
    NotStatus { id: u8, instruction: u8 },
    #[error("motor {id}: {got} bytes of data where {want} were asked for")]
    Short { id: u8, want: usize, got: usize },
}
