//! Foresight's bus across machines. A bridge node subscribes to chosen
//! services on this host's iceoryx2 bus and puts them on Zenoh under the
//! world's key prefix; its peer on the other host takes them off Zenoh and
//! publishes them on its own bus, so neither side's nodes know the link is
//! there. This crate holds what the node is made of: the wire format and its
//! signature, the frame codec, the clock offset, the Zenoh session.

pub mod auth;
pub mod clock;
pub mod codec;
pub mod link;
pub mod routes;
pub mod session;
pub mod wire;

/// The Zenoh this crate is built on, for tools that measure it.
pub use zenoh;
