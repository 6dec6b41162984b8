//! What every Foresight process shares: the messages on the bus, the bus
//! itself (iceoryx2 services under `foresight/<setup>/…`), the setup file and
//! the clock all timestamps are taken from.

pub mod bus;
pub mod clock;
pub mod msg;
pub mod setup;
pub mod stats;

pub use msg::{ActionChunk, ArmCommand, ArmState, ControlMode, FrameHeader, ImaginedHeader, Mode, PixelFormat};
