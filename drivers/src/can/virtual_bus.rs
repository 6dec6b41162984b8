//! The `virtual` interface, native: every bus opened on a channel name in
//! this process hears what the others send, as python-can's `virtual` does,
//! without Python. python-can's copies each frame for each listener under
//! the GIL (`deepcopy` of a `Message`); on the control loop's path that cost
//! p50 232 µs and p99 2.5 ms per Piper command (5 frames) with two pairs
//! running (`bench control`, AMD EPYC, 2 cores), more than the period's
//! jitter budget. python-can's own stays reachable as `python-can:virtual`.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, LazyLock, Mutex};

use foresight_runtime::clock::now_ns;

use super::bus::CanEvent;
use super::CanFrame;

struct Member {
    id: u64,
    tx: Sender<CanEvent>,
}

/// Channel name → the buses open on it.
static CHANNELS: LazyLock<Mutex<HashMap<String, Vec<Member>>>> = LazyLock::new(Default::default);
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn channels() -> std::sync::MutexGuard<'static, HashMap<String, Vec<Member>>> {
    // A panicking sender cannot leave the map half-written: recover it.
    CHANNELS.lock().unwrap_or_else(|e| e.into_inner())
}

/// One bus on a virtual channel.
pub(super) struct VirtualPort {
    channel: String,
    id: u64,
    closed: Arc<AtomicBool>,
}

impl VirtualPort {
    /// Joins `channel`; what the others send arrives on the returned receiver,
    /// stamped with the time it was sent (the moment it was "on the wire").
    pub fn open(channel: &str) -> (Self, Receiver<CanEvent>) {
        let (tx, rx) = mpsc::channel();
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        channels().entry(channel.to_string()).or_default().push(Member { id, tx });
        (Self { channel: channel.to_string(), id, closed: Arc::new(AtomicBool::new(false)) }, rx)
    }

    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::SeqCst)
    }

    /// Hands the frames, in order, to every other bus on the channel.
    pub fn send_all(&self, frames: &[CanFrame]) -> Result<(), String> {
        if self.is_closed() {
            return Err("the adapter is closed".into());
        }
        let at = now_ns();
        let map = channels();
        for member in map.get(&self.channel).into_iter().flatten().filter(|m| m.id != self.id) {
            for frame in frames {
                // A member whose handle is gone is removed on its drop.
                let _ = member.tx.send(CanEvent::Frame { frame: *frame, received_ns: at });
            }
        }
        Ok(())
    }

    /// Leaves the channel, as if the adapter were unplugged.
    pub fn close(&self) {
        if self.closed.swap(true, Ordering::SeqCst) {
            return;
        }
        let mut map = channels();
        if let Some(members) = map.get_mut(&self.channel) {
            members.retain(|m| m.id != self.id);
            if members.is_empty() {
                map.remove(&self.channel);
            }
        }
    }
}

impl Drop for VirtualPort {
    fn drop(&mut self) {
        self.close();
    }
}
