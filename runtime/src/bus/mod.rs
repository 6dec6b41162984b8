//! The bus: iceoryx2 publish-subscribe services under `foresight/<setup>/…`.
//!
//! Every setup gets its own iceoryx2 world, named by a short hash of the
//! setup's name: a file prefix (`fs<id>_`) for its shared memory in
//! `/dev/shm` and a root directory `/tmp/foresight/iox2/<id>/`. A crashed run
//! therefore leaves resources that the next run can find and remove without
//! touching anything else. (Short, because iceoryx2 puts Unix socket paths,
//! at most 107 bytes, under that root.)
//!
//! Publishers stamp each message with a sequence number and the send time and
//! then ring the run's *wake* event, so a reader can block until anything
//! arrives instead of polling.

mod ports;

use std::cell::RefCell;
use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

use crate::msg::Message;

pub use ports::{Publisher, SlicePublisher, SliceSample, SliceSubscriber, StreamStats, Subscriber, WakeListener};

type Ipc = ipc::Service;

/// Names of the run's services, relative to `foresight/<setup>/`.
pub mod topic {
    pub fn arm_state(arm: &str) -> String {
        format!("arm/{arm}/state")
    }
    pub fn arm_command(arm: &str) -> String {
        format!("arm/{arm}/command")
    }
    pub fn camera_frame(camera: &str) -> String {
        format!("camera/{camera}/frame")
    }
    pub fn bridge_status(bridge: &str) -> String {
        format!("bridge/{bridge}/status")
    }
    pub const POLICY_CHUNK: &str = "policy/chunk";
    pub const POLICY_IMAGINATION: &str = "policy/imagination";
    /// The real frames at the imagined times, once they happened (same header as the imagination's).
    pub const POLICY_IMAGINATION_REAL: &str = "policy/imagination_real";
    pub const POLICY_IMAGINATION_SCORE: &str = "policy/imagination_score";
    pub const CONTROL_MODE: &str = "control/mode";
    pub const RECORDER_STATUS: &str = "recorder/status";
    pub const RECORDER_CONTROL: &str = "recorder/control";
    pub const SIM_EPISODE: &str = "sim/episode";
    pub const SIM_STATUS: &str = "sim/status";
    pub(crate) const WAKE: &str = "wake";
}

/// Full iceoryx2 service name of a topic.
pub fn service_name(setup: &str, topic: &str) -> String {
    format!("foresight/{setup}/{topic}")
}

fn base_dir() -> PathBuf {
    std::env::var_os("FORESIGHT_RUN_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/tmp/foresight"))
}

/// Where a run of `setup` keeps its lock files.
pub fn run_dir(setup: &str) -> PathBuf {
    base_dir().join(setup)
}

/// Eight hex digits naming a setup's iceoryx2 world (FNV-1a of its name).
pub fn world_id(setup: &str) -> String {
    let mut h: u32 = 0x811c_9dc5;
    for b in setup.bytes() {
        h ^= b as u32;
        h = h.wrapping_mul(0x0100_0193);
    }
    format!("{h:08x}")
}

/// Root directory of a setup's iceoryx2 world.
pub fn iceoryx2_root(setup: &str) -> PathBuf {
    base_dir().join("iox2").join(world_id(setup))
}

/// Prefix of every file this setup's iceoryx2 world creates in `/dev/shm`.
pub fn shm_prefix(setup: &str) -> String {
    format!("fs{}_", world_id(setup))
}

/// Queue sizes of a service. Every process derives them from the message
/// kind, so opening an existing service always asks for what it has.
#[derive(Debug, Clone, Copy)]
pub struct Qos {
    pub buffer: usize,
    pub history: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_borrowed: usize,
}

impl Qos {
    /// Small, frequent messages: states, commands, chunks, mode changes.
    pub const MESSAGES: Qos = Qos { buffer: 16, history: 1, max_publishers: 4, max_subscribers: 8, max_borrowed: 2 };
    /// Camera-sized slices: a short queue; a slow reader loses old frames.
    pub const FRAMES: Qos = Qos { buffer: 3, history: 1, max_publishers: 1, max_subscribers: 6, max_borrowed: 2 };

    /// Upper bound of the shared memory one publisher of `payload` bytes
    /// needs (every subscriber's queue and borrows, the history, its loans).
    pub fn publisher_bytes(&self, payload: usize) -> u64 {
        let samples = self.max_subscribers * (self.buffer + self.max_borrowed) + self.history + 2;
        // iceoryx2 rounds slices up to powers of two when they grow.
        (samples as u64) * (payload.next_power_of_two() as u64 + 256)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("bus: {what} `{service}`: {detail}{hint}")]
    Service { what: &'static str, service: String, detail: String, hint: String },
    #[error("bus: {0}")]
    Other(String),
}

fn shm_free_bytes() -> Option<u64> {
    let path = std::ffi::CString::new("/dev/shm").ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: valid C string and writable statvfs.
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some(st.f_bavail as u64 * st.f_frsize as u64)
}

/// Checks that `/dev/shm` can hold `bytes` more, with an error that says what to do.
pub fn check_shm_room(what: &str, bytes: u64) -> Result<(), BusError> {
    match shm_free_bytes() {
        Some(free) if free < bytes => Err(BusError::Other(format!(
            "shared memory too small: {what} needs about {} MiB, /dev/shm has {} MiB free; \
             free space there or enlarge it (`sudo mount -o remount,size=4G /dev/shm`, \
             or `--shm-size` for a container), or use smaller frames",
            bytes >> 20,
            free >> 20
        ))),
        _ => Ok(()),
    }
}

fn service_error(what: &'static str, service: &str, detail: impl core::fmt::Debug) -> BusError {
    let hint = match shm_free_bytes() {
        Some(free) if free < (64 << 20) => {
            format!(" (/dev/shm has only {} MiB free: free space there or enlarge it)", free >> 20)
        }
        _ => String::new(),
    };
    BusError::Service { what, service: service.to_string(), detail: format!("{detail:?}"), hint }
}

/// iceoryx2 configuration of one setup's world.
pub fn config(setup: &str) -> Result<Config, BusError> {
    let mut config = Config::default();
    let mut root = iceoryx2_root(setup).to_string_lossy().into_owned();
    root.push('/');
    config
        .global
        .set_root_path(&Path::new(root.as_bytes()).map_err(|e| BusError::Other(format!("root path {root}: {e:?}")))?);
    config.global.prefix = FileName::new(shm_prefix(setup).as_bytes())
        .map_err(|e| BusError::Other(format!("prefix for setup `{setup}`: {e:?}")))?;
    Ok(config)
}

/// What [`remove_stale`] deleted.
#[derive(Debug, Default)]
pub struct Removed {
    pub shm_files: usize,
    pub root_dir: bool,
}

/// Deletes every shared-memory file and iceoryx2 directory of a setup's
/// world. Only call this while no process of that setup runs (the launcher
/// holds the setup's lock when it does).
pub fn remove_stale(setup: &str) -> std::io::Result<Removed> {
    let mut removed = Removed::default();
    let prefix = shm_prefix(setup);
    for entry in std::fs::read_dir("/dev/shm")? {
        let entry = entry?;
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            std::fs::remove_file(entry.path())?;
            removed.shm_files += 1;
        }
    }
    let root = iceoryx2_root(setup);
    if root.exists() {
        std::fs::remove_dir_all(&root)?;
        removed.root_dir = true;
    }
    Ok(removed)
}

/// Shared-memory files a setup's world has now (for tests and diagnostics).
pub fn shm_files(setup: &str) -> Vec<String> {
    let prefix = shm_prefix(setup);
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// One process's handle on a run's bus.
pub struct Bus {
    node: Node<Ipc>,
    setup: String,
    wake: RefCell<Option<Rc<Notifier<Ipc>>>>,
}

impl Bus {
    /// Joins the bus of `setup` as `node_name`. Signals stay with the caller:
    /// iceoryx2 installs no handlers.
    pub fn open(setup: &str, node_name: &str) -> Result<Bus, BusError> {
        let config = config(setup)?;
        let name = NodeName::new(node_name).map_err(|e| BusError::Other(format!("node name `{node_name}`: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| service_error("cannot create node", node_name, e))?;
        Ok(Bus { node, setup: setup.to_string(), wake: RefCell::new(None) })
    }

    pub fn setup(&self) -> &str {
        &self.setup
    }

    fn name(&self, topic: &str) -> Result<(String, ServiceName), BusError> {
        let full = service_name(&self.setup, topic);
        let sn = ServiceName::new(&full).map_err(|e| BusError::Other(format!("service name `{full}`: {e:?}")))?;
        Ok((full, sn))
    }

    fn wake_notifier(&self) -> Result<Rc<Notifier<Ipc>>, BusError> {
        if let Some(n) = self.wake.borrow().as_ref() {
            return Ok(n.clone());
        }
        let (full, sn) = self.name(topic::WAKE)?;
        let notifier = wake_service(&self.node, &sn)
            .map_err(|e| service_error("cannot open event", &full, e))?
            .notifier_builder()
            .create()
            .map_err(|e| service_error("cannot create notifier", &full, e))?;
        let notifier = Rc::new(notifier);
        *self.wake.borrow_mut() = Some(notifier.clone());
        Ok(notifier)
    }

    /// A publisher of fixed-size messages on `topic`.
    pub fn publisher<T: Message>(&self, topic: &str) -> Result<Publisher<T>, BusError> {
        let (full, sn) = self.name(topic)?;
        let service =
            message_service::<T>(&self.node, &sn).map_err(|e| service_error("cannot open service", &full, e))?;
        let port =
            service.publisher_builder().create().map_err(|e| service_error("cannot create publisher", &full, e))?;
        Ok(Publisher { port, wake: self.wake_notifier()?, sequence: 0, service: full })
    }

    /// A subscriber of fixed-size messages on `topic`; it gets the last
    /// message sent before it joined, if any.
    pub fn subscriber<T: Message>(&self, topic: &str) -> Result<Subscriber<T>, BusError> {
        self.message_subscriber(topic, Qos::MESSAGES.history)
    }

    /// A subscriber of what is sent from now on only: for a relay of
    /// commands, which were meant for their time (a restarted bridge must
    /// not send the last one again).
    pub fn subscriber_from_now<T: Message>(&self, topic: &str) -> Result<Subscriber<T>, BusError> {
        self.message_subscriber(topic, 0)
    }

    fn message_subscriber<T: Message>(&self, topic: &str, history: usize) -> Result<Subscriber<T>, BusError> {
        let (full, sn) = self.name(topic)?;
        let service =
            message_service::<T>(&self.node, &sn).map_err(|e| service_error("cannot open service", &full, e))?;
        let port = service
            .subscriber_builder()
            .history_request(history)
            .create()
            .map_err(|e| service_error("cannot create subscriber", &full, e))?;
        Ok(Subscriber { port, stats: StreamStats::new(&full) })
    }

    /// A publisher of `[u8]` slices (frames) with header `H`, for payloads up
    /// to `max_len` bytes. Checks `/dev/shm` has room first.
    pub fn slice_publisher<H: Message + Default>(
        &self,
        topic: &str,
        max_len: usize,
    ) -> Result<SlicePublisher<H>, BusError> {
        let (full, sn) = self.name(topic)?;
        let q = Qos::FRAMES;
        check_shm_room(&full, q.publisher_bytes(max_len))?;
        let service =
            slice_service::<H>(&self.node, &sn).map_err(|e| service_error("cannot open service", &full, e))?;
        let port = service
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| service_error("cannot create publisher", &full, e))?;
        Ok(SlicePublisher { port, wake: self.wake_notifier()?, sequence: 0, service: full })
    }

    pub fn slice_subscriber<H: Message + Default>(&self, topic: &str) -> Result<SliceSubscriber<H>, BusError> {
        let (full, sn) = self.name(topic)?;
        let service =
            slice_service::<H>(&self.node, &sn).map_err(|e| service_error("cannot open service", &full, e))?;
        let port =
            service.subscriber_builder().create().map_err(|e| service_error("cannot create subscriber", &full, e))?;
        Ok(SliceSubscriber { port, stats: StreamStats::new(&full) })
    }

    /// Blocks a reader until any publisher of the run sends.
    pub fn wake_listener(&self) -> Result<WakeListener, BusError> {
        let (full, sn) = self.name(topic::WAKE)?;
        let listener = wake_service(&self.node, &sn)
            .map_err(|e| service_error("cannot open event", &full, e))?
            .listener_builder()
            .create()
            .map_err(|e| service_error("cannot create listener", &full, e))?;
        Ok(WakeListener { listener })
    }
}

fn wake_service(
    node: &Node<Ipc>,
    name: &ServiceName,
) -> Result<
    iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    iceoryx2::service::builder::event::EventOpenOrCreateError,
> {
    node.service_builder(name).event().max_notifiers(64).max_listeners(16).max_nodes(64).open_or_create()
}

type MessageFactory<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>;

/// Every process opens a message service with the same settings.
fn message_service<T: Message>(
    node: &Node<Ipc>,
    name: &ServiceName,
) -> Result<MessageFactory<T>, iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError> {
    let q = Qos::MESSAGES;
    node.service_builder(name)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(q.history)
        .subscriber_max_buffer_size(q.buffer)
        .subscriber_max_borrowed_samples(q.max_borrowed)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(32)
        .open_or_create()
}

type SliceFactory<H> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], H>;

fn slice_service<H: Message + Default>(
    node: &Node<Ipc>,
    name: &ServiceName,
) -> Result<SliceFactory<H>, iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError> {
    let q = Qos::FRAMES;
    node.service_builder(name)
        .publish_subscribe::<[u8]>()
        .user_header::<H>()
        .enable_safe_overflow(true)
        .history_size(q.history)
        .subscriber_max_buffer_size(q.buffer)
        .subscriber_max_borrowed_samples(q.max_borrowed)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(32)
        .open_or_create()
}

/// Removes what dead processes of a running setup left in its iceoryx2
/// world (their ports, so a restarted node can take their place). Returns
/// how many dead nodes were cleaned.
pub fn cleanup_dead_nodes(setup: &str) -> Result<usize, BusError> {
    let config = config(setup)?;
    let mut dead = Vec::new();
    Node::<Ipc>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| BusError::Other(format!("cannot list the nodes of setup `{setup}`: {e:?}")))?;
    let n = dead.len();
    for view in dead {
        view.blocking_remove_stale_resources(Duration::from_secs(1))
            .map_err(|e| BusError::Other(format!("cannot clean up a dead node of setup `{setup}`: {e:?}")))?;
    }
    Ok(n)
}
