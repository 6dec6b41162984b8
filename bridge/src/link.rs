//! Whether the peer is there, who it is, and how far its clock is from
//! ours. Each bridge answers pings on `<prefix>/@bridge/ping` and pings its
//! peer there ten times a second; an answer within `timeout` keeps the link
//! up. Pings and answers are signed with the access key, so a peer with
//! another key is refused by name instead of silently ignored.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foresight_runtime::clock::now_ns;
use foresight_runtime::stats::LatencySamples;
use zenoh::query::{ConsolidationMode, Query, QueryTarget};
use zenoh::sample::Locality;
use zenoh::Wait;

use crate::auth::{AccessKey, AuthError};
use crate::clock::{ClockOffset, Exchange};

const PING_PERIOD: Duration = Duration::from_millis(100);

/// The link as the node sees it.
#[derive(Debug, Clone, Default)]
pub struct LinkState {
    pub up: bool,
    /// The peer bridge's name, once it answered.
    pub peer: String,
    /// Peer clock minus ours, ns.
    pub offset_ns: i64,
    pub rtt_ns: Option<u64>,
    /// Why the peer is refused (another access key), if it is.
    pub refused: Option<String>,
    /// The peer said goodbye (its run stopped), and why.
    pub closed: Option<String>,
}

struct Shared {
    state: LinkState,
    /// Every round trip, µs (bounded; for the node's summary), kept out of
    /// `state`, which the node copies every loop.
    round_trips: LatencySamples,
    offset: ClockOffset,
    last_answer: Option<Instant>,
    /// The peer that said goodbye, and when: its answers still in flight do not count.
    bye: Option<(String, Instant)>,
    stop: bool,
}

/// The ping answerer and the pinger of one bridge.
pub struct Link {
    shared: Arc<Mutex<Shared>>,
    thread: Option<std::thread::JoinHandle<()>>,
    _queryable: zenoh::query::Queryable<()>,
    _goodbyes: zenoh::pubsub::Subscriber<()>,
    session: zenoh::Session,
    bye_key: String,
    key: AccessKey,
    name: String,
    /// Added to this host's clock in what it sends (tests stand in a second host with it).
    pub skew_ns: i64,
}

fn ping_key(prefix: &str) -> String {
    format!("{prefix}/@bridge/ping")
}

fn bye_key(prefix: &str) -> String {
    format!("{prefix}/@bridge/bye")
}

/// A clock reading with the test skew added.
fn skewed(skew_ns: i64) -> u64 {
    (now_ns() as i64 + skew_ns).max(0) as u64
}

impl Link {
    pub fn start(
        session: &zenoh::Session,
        prefix: &str,
        name: &str,
        key: AccessKey,
        timeout: Duration,
        skew_ns: i64,
    ) -> zenoh::Result<Link> {
        let shared = Arc::new(Mutex::new(Shared {
            state: LinkState::default(),
            round_trips: LatencySamples::default(),
            offset: ClockOffset::default(),
            last_answer: None,
            bye: None,
            stop: false,
        }));
        let answer_key = key.clone();
        let me = name.to_string();
        let queryable = session
            .declare_queryable(ping_key(prefix))
            .allowed_origin(Locality::Remote)
            .callback({
                let warned = Mutex::new(String::new());
                move |q: Query| answer(&q, &answer_key, &me, skew_ns, &warned)
            })
            .wait()?;
        let (s, bye) = (shared.clone(), key.clone());
        let goodbyes = session
            .declare_subscriber(bye_key(prefix))
            .allowed_origin(Locality::Remote)
            .callback(move |sample| {
                let Ok(b) = bye.verify(&sample.payload().to_bytes()).map(<[u8]>::to_vec) else { return };
                let text = String::from_utf8_lossy(&b).into_owned();
                let (peer, why) = text.split_once('\n').unwrap_or((&text, ""));
                let mut s = s.lock().expect("link state");
                s.last_answer = None;
                s.state.up = false;
                s.state.closed = Some(format!("`{peer}` closed the link: {why}"));
                s.bye = Some((peer.to_string(), Instant::now()));
            })
            .wait()?;
        let (s, ping_session, key_expr, ping_auth) = (shared.clone(), session.clone(), ping_key(prefix), key.clone());
        let thread = std::thread::Builder::new()
            .name("bridge-ping".into())
            .spawn(move || ping_loop(&ping_session, &key_expr, &ping_auth, timeout, &s))
            .expect("spawn the ping thread");
        Ok(Link {
            shared,
            thread: Some(thread),
            _queryable: queryable,
            _goodbyes: goodbyes,
            session: session.clone(),
            bye_key: bye_key(prefix),
            key,
            name: name.to_string(),
            skew_ns,
        })
    }

    /// Tells the peer this side is going, and why, so that it need not wait
    /// out the link timeout to know.
    pub fn close(&self, why: &str) {
        let bytes = self.key.sign(format!("{}\n{why}", self.name).into_bytes());
        if let Err(e) = self.session.put(&self.bye_key, bytes).wait() {
            tracing::debug!("could not say goodbye: {e}");
        }
    }

    pub fn state(&self) -> LinkState {
        self.shared.lock().expect("link state").state.clone()
    }

    /// Every round trip so far, µs.
    pub fn round_trips(&self) -> LatencySamples {
        self.shared.lock().expect("link state").round_trips.clone()
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shared.lock().expect("link state").stop = true;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Answers a ping: our clock on arrival and our name, signed.
fn answer(q: &Query, key: &AccessKey, me: &str, skew_ns: i64, warned: &Mutex<String>) {
    let t1 = skewed(skew_ns);
    let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let reply = match key.verify(&payload) {
        Ok(ping) if ping.len() == 8 => {
            let mut b = ping.to_vec();
            b.extend_from_slice(&t1.to_le_bytes());
            b.extend_from_slice(me.as_bytes());
            q.reply(q.key_expr().clone(), key.sign(b)).wait()
        }
        Ok(_) => q.reply_err("a malformed ping").wait(),
        Err(e) => {
            // Once per reason, not ten times a second.
            let mut last = warned.lock().expect("warned");
            if *last != e.to_string() {
                *last = e.to_string();
                tracing::warn!("refused a ping: {e}");
            }
            q.reply_err(refusal_seen_by_peer(&e)).wait()
        }
    };
    if let Err(e) = reply {
        tracing::debug!("could not answer a ping: {e}");
    }
}

/// What the pinging side is told when we refuse its ping.
fn refusal_seen_by_peer(e: &AuthError) -> &'static str {
    match e {
        AuthError::WrongKey => "the peer holds a different access key",
        AuthError::Unsigned => "the peer requires an access key and this bridge has none",
        AuthError::UnexpectedSignature => "the peer has no access key and this bridge uses one",
    }
}

fn ping_loop(session: &zenoh::Session, key_expr: &str, key: &AccessKey, timeout: Duration, shared: &Mutex<Shared>) {
    loop {
        let started = Instant::now();
        if shared.lock().expect("link state").stop {
            return;
        }
        let t0 = now_ns();
        let sent = session
            .get(key_expr)
            .payload(key.sign(t0.to_le_bytes().to_vec()))
            .allowed_destination(Locality::Remote)
            // Every answerer, each answer: a second peer for one world must be seen.
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .wait();
        let mut answered = None;
        let mut refused = None;
        if let Ok(replies) = sent {
            while let Ok(reply) = replies.recv() {
                let t3 = now_ns();
                match reply.result() {
                    Ok(sample) => match key.verify(&sample.payload().to_bytes()) {
                        Ok(b) if b.len() >= 16 && b[..8] == t0.to_le_bytes() => {
                            let t1 = u64::from_le_bytes(b[8..16].try_into().expect("8 bytes"));
                            let peer = String::from_utf8_lossy(&b[16..]).into_owned();
                            if let Some((_, other)) = answered.as_ref().filter(|(_, p)| *p != peer) {
                                // Two policies for one world would both drive its arms.
                                refused = Some(format!(
                                    "two bridges answer under {key_expr}: `{other}` and `{peer}`; one world takes one peer"
                                ));
                            }
                            answered = Some((Exchange::new(t0, t1, t3), peer));
                        }
                        Ok(_) => refused = Some("the peer answers pings in another format".to_string()),
                        Err(e) => refused = Some(e.to_string()),
                    },
                    Err(e) => refused = Some(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
                }
            }
        }
        {
            let mut s = shared.lock().expect("link state");
            let said_bye = |peer: &str| s.bye.as_ref().is_some_and(|(p, at)| p == peer && at.elapsed() < timeout);
            let answered = answered.filter(|(_, peer)| !said_bye(peer));
            match answered.filter(|_| refused.is_none()) {
                Some((exchange, peer)) => {
                    s.state.closed = None;
                    s.offset.add(exchange);
                    s.last_answer = Some(Instant::now());
                    s.state.peer = peer;
                    s.state.refused = None;
                    s.state.rtt_ns = Some(exchange.rtt_ns);
                    s.state.offset_ns = s.offset.offset_ns();
                    s.round_trips.record_us(exchange.rtt_ns as f64 / 1e3);
                }
                // A round nobody answered leaves a refusal standing: the
                // peer has not changed its key by going quiet (clearing it
                // had hidden a refusal that only the first ping received).
                None if refused.is_some() => s.state.refused = refused,
                None => {}
            }
            s.state.up = s.state.refused.is_none() && s.last_answer.is_some_and(|t| t.elapsed() < timeout);
            if !s.state.up {
                // A peer that comes back may be another host, or rebooted: measure afresh.
                s.offset.clear();
            }
        }
        std::thread::sleep(PING_PERIOD.saturating_sub(started.elapsed()));
    }
}
