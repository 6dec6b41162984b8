//! `bridge/<name>/status`: what a bridge node knows of its link, a few
//! times a second, for the console (hold on a lost link) and the report.

use iceoryx2::prelude::ZeroCopySend;

use crate::msg::{Header, Message};

#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("foresight::BridgeStatus")]
pub struct BridgeStatus {
    pub header: Header,
    /// 1 while the peer answers pings within the link timeout.
    pub up: u32,
    /// 1 while the peer is refused (another access key, or none).
    pub refused: u32,
    /// Latest ping round trip, µs (0 before the first).
    pub rtt_us: u32,
    /// Since the last arm command arrived over the link, ms (`u32::MAX`: none yet).
    pub quiet_ms: u32,
    /// The peer's clock minus ours, ns.
    pub offset_ns: i64,
    /// Samples and bytes put on the link and taken off it.
    pub sent: u64,
    pub received: u64,
    pub bytes_out: u64,
    pub bytes_in: u64,
    /// Commands and chunks dropped on arrival for being older than `max_age_ms`.
    pub stale: u64,
    /// Samples dropped for a missing or wrong signature.
    pub rejected: u64,
    peer_len: u32,
    why_len: u32,
    peer: [u8; 32],
    why: [u8; 96],
}

fn text(bytes: &mut [u8], s: &str) -> u32 {
    let mut n = s.len().min(bytes.len());
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    bytes[..n].copy_from_slice(&s.as_bytes()[..n]);
    n as u32
}

impl BridgeStatus {
    pub fn new(up: bool, peer: &str, why: &str) -> Self {
        let mut s = BridgeStatus {
            header: Header::default(),
            up: up as u32,
            refused: 0,
            rtt_us: 0,
            quiet_ms: u32::MAX,
            offset_ns: 0,
            sent: 0,
            received: 0,
            bytes_out: 0,
            bytes_in: 0,
            stale: 0,
            rejected: 0,
            peer_len: 0,
            why_len: 0,
            peer: [0; 32],
            why: [0; 96],
        };
        s.peer_len = text(&mut s.peer, peer);
        s.why_len = text(&mut s.why, why);
        s
    }

    /// The peer bridge's name ("" before it answered).
    pub fn peer(&self) -> &str {
        core::str::from_utf8(&self.peer[..(self.peer_len as usize).min(32)]).unwrap_or("")
    }

    /// Why the link is down or the peer refused, in a few words.
    pub fn why(&self) -> &str {
        core::str::from_utf8(&self.why[..(self.why_len as usize).min(96)]).unwrap_or("")
    }
}

impl Message for BridgeStatus {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}
