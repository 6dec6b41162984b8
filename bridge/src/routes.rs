//! One route per carried topic: off this host's bus onto Zenoh (export), or
//! off Zenoh onto this host's bus (import).
//!
//! - Frames and imagined frames: newest only. The exporter reads the latest
//!   sample, Zenoh drops instead of queueing under congestion, and the
//!   importer keeps one sample. A lockstep world's camera frames are the
//!   exception: reliable, as messages are.
//! - Everything else: every message, in order, reliably (Zenoh blocks).
//! - Imported arm commands older than `max_age_ms` (measured in this
//!   host's clock, after the offset) are dropped; so are those that arrive
//!   outside policy mode on the side that owns the mode.
//! - State-like topics (mode, sim status, arm states, camera frames) send
//!   their last sample again when the peer's subscriber appears or the link
//!   comes back: Zenoh does not keep a sample put before anyone listened,
//!   and a lockstep sim publishes an episode's first observation once.
//! - Nothing is imported that lacks the access key's signature.

use foresight_runtime::bus::{Bus, BusError, Publisher, SlicePublisher, SliceSubscriber, Subscriber};
use foresight_runtime::msg::{
    ActionChunk, ArmCommand, ArmState, ControlMode, Episode, FrameHeader, ImaginationScore, ImaginedHeader, Message,
    SimStatus,
};
use foresight_runtime::setup::FrameCodec;
use zenoh::bytes::ZBytes;
use zenoh::handlers::{FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;
use zenoh::Wait;

use crate::auth::AccessKey;
use crate::codec::{self, CodecError};
use crate::link::LinkState;
use crate::wire::{self, Body, Retime, WireError};

#[derive(Debug, thiserror::Error)]
pub enum RouteError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("`{topic}`: {source}")]
    Codec { topic: String, source: CodecError },
    #[error("`{topic}`: cannot {what} on Zenoh: {detail}")]
    Zenoh { topic: String, what: &'static str, detail: String },
}

/// What the routes have moved, for the status and the report.
#[derive(Debug, Default, Clone)]
pub struct Counters {
    pub sent: u64,
    pub received: u64,
    pub bytes_out: u64,
    pub bytes_in: u64,
    pub stale: u64,
    /// Commands that arrived while this side's mode was not policy.
    pub outside_policy: u64,
    pub rejected: u64,
    /// When the last arm command was published here (this host's clock), ns.
    pub last_command_ns: Option<u64>,
    /// Why the last sample was rejected.
    pub last_rejection: Option<String>,
}

/// What one pump of the routes needs to know.
pub struct Pump<'a> {
    pub bus: &'a Bus,
    pub key: &'a AccessKey,
    pub link: &'a LinkState,
    /// This host's test skew (added to every time it sends).
    pub skew_ns: i64,
    pub now_ns: u64,
    pub max_age_ns: u64,
    /// Imported arm commands reach the arms (this side owns the mode and it
    /// is policy, or the mode is not this side's to say).
    pub commands_allowed: bool,
    pub counters: &'a mut Counters,
}

pub trait Route {
    fn topic(&self) -> &str;
    fn pump(&mut self, p: &mut Pump) -> Result<(), RouteError>;
    /// The link came (back) up: state-like topics send their last value again.
    fn link_up(&mut self, _p: &mut Pump) -> Result<(), RouteError> {
        Ok(())
    }
    /// Imports: hand the last sample to this host's subscribers that joined
    /// since it was relayed (a node that starts after the peer's mode came
    /// would otherwise never learn it: the mode is sent on change only).
    fn update_connections(&self) -> Result<(), RouteError> {
        Ok(())
    }
}

/// How a topic's samples travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carriage {
    /// Newest only.
    Latest,
    /// Every one, in order; `max_age` drops the ones that arrive too late.
    Every { max_age: bool },
}

fn zenoh_err<'t>(topic: &'t str, what: &'static str) -> impl Fn(zenoh::Error) -> RouteError + 't {
    move |e| RouteError::Zenoh { topic: topic.to_string(), what, detail: e.to_string() }
}

fn publisher(
    session: &zenoh::Session,
    key: String,
    carriage: Carriage,
) -> Result<zenoh::pubsub::Publisher<'static>, RouteError> {
    let (congestion, priority) = match carriage {
        Carriage::Latest => (CongestionControl::Drop, Priority::DataHigh),
        Carriage::Every { .. } => (CongestionControl::Block, Priority::InteractiveHigh),
    };
    let topic = key.clone();
    session
        .declare_publisher(key)
        .congestion_control(congestion)
        .priority(priority)
        .express(true)
        .wait()
        .map_err(zenoh_err(&topic, "declare a publisher"))
}

/// Where an export puts its samples: the topic's Zenoh publisher and, for
/// a state-like topic, its last sample, kept to be sent again.
struct Outlet {
    topic: String,
    zpub: zenoh::pubsub::Publisher<'static>,
    /// State-like topics only.
    kept: Option<Kept>,
}

#[derive(Default)]
struct Kept {
    /// Shared with what was put, not copied.
    last: Option<ZBytes>,
    /// A subscriber of the peer's has been known here. Until then a sample
    /// reaches no one; after, losing it is losing the link, and the link's
    /// coming back sends the last sample again.
    peer_seen: bool,
}

impl Outlet {
    fn new(topic: &str, zpub: zenoh::pubsub::Publisher<'static>, state_like: bool) -> Self {
        Outlet { topic: topic.to_string(), zpub, kept: state_like.then(Kept::default) }
    }

    /// Whether the peer's subscriber is known here.
    fn matched(&self) -> bool {
        self.zpub.matching_status().wait().is_ok_and(|m| m.matching())
    }

    fn put(&mut self, bytes: Vec<u8>, c: &mut Counters) -> Result<(), RouteError> {
        let bytes = ZBytes::from(bytes);
        // Asked only until the peer is first seen: not on every sample.
        let seen_now = self.kept.as_ref().is_some_and(|k| !k.peer_seen) && self.matched();
        if let Some(k) = self.kept.as_mut() {
            k.peer_seen |= seen_now;
            k.last = Some(bytes.clone());
        }
        self.send(bytes, c)
    }

    /// The last sample again if it was put before the peer listened and now
    /// it does, or (`always`: the link came back) in any case.
    fn again(&mut self, always: bool, c: &mut Counters) -> Result<(), RouteError> {
        let Some(k) = self.kept.as_ref() else { return Ok(()) };
        let Some(bytes) = k.last.clone() else { return Ok(()) };
        if !always && k.peer_seen {
            return Ok(());
        }
        let matched = self.matched();
        if !always && !matched {
            return Ok(());
        }
        // Not yet matched when the link came back: sent again once it is.
        self.kept.as_mut().expect("checked").peer_seen = matched;
        self.send(bytes, c)
    }

    fn send(&self, bytes: ZBytes, c: &mut Counters) -> Result<(), RouteError> {
        c.sent += 1;
        c.bytes_out += bytes.len() as u64;
        self.zpub.put(bytes).wait().map_err(zenoh_err(&self.topic, "put"))
    }
}

/// A fixed-size message topic off the bus onto Zenoh.
pub struct ExportMessages<T: Message + Retime> {
    sub: Subscriber<T>,
    out: Outlet,
}

impl<T: Message + Retime> Route for ExportMessages<T> {
    fn topic(&self) -> &str {
        &self.out.topic
    }

    fn pump(&mut self, p: &mut Pump) -> Result<(), RouteError> {
        while let Some(mut m) = self.sub.try_recv()? {
            m.retime(-p.skew_ns);
            self.out.put(p.key.sign(wire::encode(Body::Message, &m, &[])), p.counters)?;
        }
        self.out.again(false, p.counters)
    }

    fn link_up(&mut self, p: &mut Pump) -> Result<(), RouteError> {
        self.out.again(true, p.counters)
    }
}

/// A slice's header and bytes into one sample.
type Encode<H> = Box<dyn Fn(&H, &[u8]) -> Result<Vec<u8>, CodecError>>;
/// One sample back into a slice's header and bytes.
type Decode<H> = fn(&[u8]) -> Result<(H, Vec<u8>), CodecError>;

/// A slice topic (frames) off the bus onto Zenoh, newest only.
pub struct ExportSlices<H: Message + Default + Retime> {
    sub: SliceSubscriber<H>,
    out: Outlet,
    encode: Encode<H>,
}

impl<H: Message + Default + Retime> Route for ExportSlices<H> {
    fn topic(&self) -> &str {
        &self.out.topic
    }

    fn pump(&mut self, p: &mut Pump) -> Result<(), RouteError> {
        let Some(sample) = self.sub.latest()? else {
            return self.out.again(false, p.counters);
        };
        let mut header = *sample.header();
        header.retime(-p.skew_ns);
        let bytes = (self.encode)(&header, sample.bytes())
            .map_err(|source| RouteError::Codec { topic: self.out.topic.clone(), source })?;
        drop(sample);
        self.out.put(p.key.sign(bytes), p.counters)
    }

    fn link_up(&mut self, p: &mut Pump) -> Result<(), RouteError> {
        self.out.again(true, p.counters)
    }
}

/// The signed, decodable bytes of an arriving sample, or `None` (counted).
fn accept(sample: &Sample, p: &mut Pump) -> Option<Vec<u8>> {
    let bytes = sample.payload().to_bytes();
    p.counters.received += 1;
    p.counters.bytes_in += bytes.len() as u64;
    // The signature, not the ping, decides: a sample may land just before
    // this side's first ping answer.
    match p.key.verify(&bytes) {
        Ok(b) => Some(b.to_vec()),
        Err(e) => {
            p.counters.rejected += 1;
            p.counters.last_rejection = Some(e.to_string());
            None
        }
    }
}

fn reject(p: &mut Pump, topic: &str, e: impl std::fmt::Display) {
    p.counters.rejected += 1;
    p.counters.last_rejection = Some(format!("`{topic}`: {e}"));
}

/// A fixed-size message topic off Zenoh onto the bus.
pub struct ImportMessages<T: Message + Retime> {
    topic: String,
    zsub: zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>,
    out: Publisher<T>,
    max_age: bool,
}

impl<T: Message + Retime> Route for ImportMessages<T> {
    fn topic(&self) -> &str {
        &self.topic
    }

    fn pump(&mut self, p: &mut Pump) -> Result<(), RouteError> {
        while let Ok(Some(sample)) = self.zsub.try_recv() {
            let Some(bytes) = accept(&sample, p) else { continue };
            let mut m: T = match wire::decode_message(&bytes) {
                Ok(m) => m,
                Err(e) => {
                    reject(p, &self.topic, e);
                    continue;
                }
            };
            // After a hold, commands still on the way must not move the arms again.
            if self.max_age && !p.commands_allowed {
                p.counters.outside_policy += 1;
                continue;
            }
            // A command's age needs the clock offset: none is executed before it is measured.
            if self.max_age && !p.link.up {
                p.counters.stale += 1;
                continue;
            }
            m.retime(p.link.offset_ns);
            let age_ns = p.now_ns.saturating_sub(m.header().timestamp_ns);
            if self.max_age && age_ns > p.max_age_ns {
                tracing::debug!("`{}`: dropped a message {:.1} ms old", self.topic, age_ns as f64 / 1e6);
                p.counters.stale += 1;
                continue;
            }
            self.out.relay(m)?;
            if self.max_age {
                p.counters.last_command_ns = Some(p.now_ns);
            }
        }
        Ok(())
    }

    fn update_connections(&self) -> Result<(), RouteError> {
        Ok(self.out.update_connections()?)
    }
}

/// A slice topic off Zenoh onto the bus, newest only. The bus publisher is
/// made on the first sample, at its size (the other host knows it).
pub struct ImportSlices<H: Message + Default + Retime> {
    topic: String,
    zsub: zenoh::pubsub::Subscriber<RingChannelHandler<Sample>>,
    out: Option<SlicePublisher<H>>,
    decode: Decode<H>,
}

impl<H: Message + Default + Retime> Route for ImportSlices<H> {
    fn topic(&self) -> &str {
        &self.topic
    }

    fn pump(&mut self, p: &mut Pump) -> Result<(), RouteError> {
        let Ok(Some(sample)) = self.zsub.try_recv() else {
            return Ok(());
        };
        let Some(bytes) = accept(&sample, p) else {
            return Ok(());
        };
        let (mut header, payload) = match (self.decode)(&bytes) {
            Ok(d) => d,
            Err(e) => {
                reject(p, &self.topic, e);
                return Ok(());
            }
        };
        header.retime(p.link.offset_ns);
        if self.out.is_none() {
            self.out = Some(p.bus.slice_publisher(&self.topic, payload.len())?);
        }
        let out = self.out.as_mut().expect("made above");
        out.relay_with(header, payload.len(), |b| b.copy_from_slice(&payload))?;
        Ok(())
    }

    fn update_connections(&self) -> Result<(), RouteError> {
        match self.out.as_ref() {
            Some(out) => Ok(out.update_connections()?),
            None => Ok(()),
        }
    }
}

fn decode_raw<H: Copy>(bytes: &[u8]) -> Result<(H, Vec<u8>), CodecError> {
    let (body, header, payload) = wire::decode::<H>(bytes)?;
    match body {
        Body::Raw => Ok((header, payload.to_vec())),
        other => Err(WireError::Unexpected(other, Body::Raw).into()),
    }
}

/// How the routes are made: the session, the key prefix, the frame codec.
pub struct RouteMaker<'a> {
    pub bus: &'a Bus,
    pub session: &'a zenoh::Session,
    pub prefix: &'a str,
    pub codec: FrameCodec,
    pub jpeg_quality: u8,
    /// The world is a lockstep sim: camera frames travel like messages
    /// (reliable, in order with the status). The sim waits for the policy
    /// at every step, so no queue can build, and a frame dropped there
    /// would leave the policy a step behind.
    pub lockstep: bool,
}

/// What a topic carries, by its name.
fn carriage(topic: &str) -> Carriage {
    let parts: Vec<&str> = topic.split('/').collect();
    match parts.as_slice() {
        ["camera", _, "frame"] | ["policy", "imagination"] | ["policy", "imagination_real"] => Carriage::Latest,
        ["arm", _, "command"] => Carriage::Every { max_age: true },
        _ => Carriage::Every { max_age: false },
    }
}

/// Whether a topic is a state, whose last sample is worth sending again to
/// a peer that missed it (a command or a chunk is not: it was meant for then).
fn state_like(topic: &str) -> bool {
    let parts: Vec<&str> = topic.split('/').collect();
    matches!(
        parts.as_slice(),
        ["control", "mode"] | ["sim", "status"] | ["sim", "episode"] | ["arm", _, "state"] | ["camera", _, "frame"]
    )
}

impl RouteMaker<'_> {
    fn key(&self, topic: &str) -> String {
        format!("{}/{topic}", self.prefix)
    }

    fn export_messages<T: Message + Retime>(&self, topic: &str) -> Result<Box<dyn Route>, RouteError> {
        let (c, state) = (carriage(topic), state_like(topic));
        // A state's last sample is worth sending on start; a command or a chunk is not.
        let sub = match state {
            true => self.bus.subscriber(topic)?,
            false => self.bus.subscriber_from_now(topic)?,
        };
        Ok(Box::new(ExportMessages::<T> {
            sub,
            out: Outlet::new(topic, publisher(self.session, self.key(topic), c)?, state),
        }))
    }

    fn import_messages<T: Message + Retime>(&self, topic: &str) -> Result<Box<dyn Route>, RouteError> {
        let zsub = self.session.declare_subscriber(self.key(topic)).wait().map_err(zenoh_err(topic, "subscribe"))?;
        Ok(Box::new(ImportMessages::<T> {
            topic: topic.to_string(),
            zsub,
            out: self.bus.publisher(topic)?,
            max_age: matches!(carriage(topic), Carriage::Every { max_age: true, .. }),
        }))
    }

    fn import_slices<H: Message + Default + Retime>(
        &self,
        topic: &str,
        decode: Decode<H>,
    ) -> Result<Box<dyn Route>, RouteError> {
        let zsub = self
            .session
            .declare_subscriber(self.key(topic))
            .with(RingChannel::new(1))
            .wait()
            .map_err(zenoh_err(topic, "subscribe"))?;
        Ok(Box::new(ImportSlices::<H> { topic: topic.to_string(), zsub, out: None, decode }))
    }

    /// The route that sends `topic` to the peer.
    pub fn export(&self, topic: &str) -> Result<Box<dyn Route>, RouteError> {
        let parts: Vec<&str> = topic.split('/').collect();
        match parts.as_slice() {
            ["camera", _, "frame"] => {
                let (codec, quality) = (self.codec, self.jpeg_quality);
                let carriage = match self.lockstep {
                    true => Carriage::Every { max_age: false },
                    false => Carriage::Latest,
                };
                Ok(Box::new(ExportSlices::<FrameHeader> {
                    sub: self.bus.slice_subscriber(topic)?,
                    out: Outlet::new(topic, publisher(self.session, self.key(topic), carriage)?, state_like(topic)),
                    encode: Box::new(move |h, b| codec::encode_frame(h, b, codec, quality)),
                }))
            }
            ["policy", "imagination"] | ["policy", "imagination_real"] => {
                Ok(Box::new(ExportSlices::<ImaginedHeader> {
                    sub: self.bus.slice_subscriber(topic)?,
                    out: Outlet::new(topic, publisher(self.session, self.key(topic), Carriage::Latest)?, false),
                    encode: Box::new(|h, b| Ok(wire::encode(Body::Raw, h, b))),
                }))
            }
            ["arm", _, "state"] => self.export_messages::<ArmState>(topic),
            ["arm", _, "command"] => self.export_messages::<ArmCommand>(topic),
            ["policy", "chunk"] => self.export_messages::<ActionChunk>(topic),
            ["policy", "imagination_score"] => self.export_messages::<ImaginationScore>(topic),
            ["control", "mode"] => self.export_messages::<ControlMode>(topic),
            ["sim", "status"] => self.export_messages::<SimStatus>(topic),
            ["sim", "episode"] => self.export_messages::<Episode>(topic),
            _ => unreachable!("the setup check allows only bridgeable topics, not `{topic}`"),
        }
    }

    /// The route that takes `topic` from the peer.
    pub fn import(&self, topic: &str) -> Result<Box<dyn Route>, RouteError> {
        let parts: Vec<&str> = topic.split('/').collect();
        match parts.as_slice() {
            ["camera", _, "frame"] => self.import_slices::<FrameHeader>(topic, codec::decode_frame),
            ["policy", "imagination"] | ["policy", "imagination_real"] => {
                self.import_slices::<ImaginedHeader>(topic, decode_raw::<ImaginedHeader>)
            }
            ["arm", _, "state"] => self.import_messages::<ArmState>(topic),
            ["arm", _, "command"] => self.import_messages::<ArmCommand>(topic),
            ["policy", "chunk"] => self.import_messages::<ActionChunk>(topic),
            ["policy", "imagination_score"] => self.import_messages::<ImaginationScore>(topic),
            ["control", "mode"] => self.import_messages::<ControlMode>(topic),
            ["sim", "status"] => self.import_messages::<SimStatus>(topic),
            ["sim", "episode"] => self.import_messages::<Episode>(topic),
            _ => unreachable!("the setup check allows only bridgeable topics, not `{topic}`"),
        }
    }
}
