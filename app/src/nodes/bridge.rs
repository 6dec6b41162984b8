//! The bridge node: this host's chosen services to and from its peer over
//! Zenoh (see `foresight-bridge`). It says how the link is on
//! `bridge/<name>/status` ten times a second; the console holds the
//! followers when it goes down.

use std::time::{Duration, Instant};

use anyhow::Context;
use foresight_bridge::auth::AccessKey;
use foresight_bridge::link::{Link, LinkState};
use foresight_bridge::routes::{Counters, Pump, Route, RouteMaker};
use foresight_bridge::session;
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{BridgeStatus, ControlMode, Mode};
use foresight_runtime::setup::{BridgeSpec, Setup};

use crate::signals;

const STATUS_PERIOD: Duration = Duration::from_millis(100);

/// Tests stand a second host in with a clock this far ahead (ns).
const SKEW_ENV: &str = "FORESIGHT_BRIDGE_CLOCK_SKEW_NS";

pub fn run(bus: &Bus, setup: &Setup, spec: &BridgeSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let key = AccessKey::new(spec.access_key(setup)?.as_deref());
    let skew_ns: i64 = match std::env::var(SKEW_ENV) {
        Ok(v) => v.parse().with_context(|| format!("${SKEW_ENV} = `{v}` is not a number of ns"))?,
        Err(_) => 0,
    };
    if skew_ns != 0 {
        tracing::warn!("bridge `{name}`: this host's clock reads {} ms ahead (${SKEW_ENV})", skew_ns / 1_000_000);
    }
    let zenoh = session::open(setup, spec)?;
    let prefix = spec.prefix(setup);
    let timeout = Duration::from_secs_f64(spec.link_timeout_ms / 1e3);
    let maker = RouteMaker {
        bus,
        session: &zenoh,
        prefix: &prefix,
        codec: spec.frames,
        jpeg_quality: spec.jpeg_quality,
        lockstep: setup.sim.as_ref().is_some_and(|s| !s.realtime),
    };
    let exports = BridgeSpec::topics(setup, &spec.export);
    let mut routes: Vec<Box<dyn Route>> = Vec::new();
    for t in &exports {
        routes.push(maker.export(t)?);
    }
    let exported = routes.len();
    for t in BridgeSpec::topics(setup, &spec.import) {
        routes.push(maker.import(&t)?);
    }
    // Pings are answered only once the routes' subscribers are declared, so
    // a peer that sees the link up finds them (what it puts before then is lost).
    let link = Link::start(&zenoh, &prefix, name, key.clone(), timeout, skew_ns)
        .map_err(|e| anyhow::anyhow!("bridge `{name}`: cannot answer pings on {prefix}: {e}"))?;
    let list = |r: &[Box<dyn Route>]| r.iter().map(|r| r.topic()).collect::<Vec<_>>().join(", ");
    tracing::info!(
        "bridge `{name}` on {prefix} ({}): exports {}; imports {}",
        [&spec.listen[..], &spec.connect[..]].concat().join(", "),
        list(&routes[..exported]),
        list(&routes[exported..])
    );

    // The side that sends the mode owns it: commands from the peer reach its arms only in policy mode.
    let mut modes = match exports.iter().any(|t| t == topic::CONTROL_MODE) {
        true => Some(bus.subscriber::<ControlMode>(topic::CONTROL_MODE)?),
        false => None,
    };
    let mut mode = None;
    let mut status_out = bus.publisher::<BridgeStatus>(&topic::bridge_status(name))?;
    let wake = bus.wake_listener()?;
    let mut counters = Counters::default();
    let max_age_ns = (spec.max_age_ms * 1e6) as u64;
    let mut was = LinkState::default();
    let mut reported_rejections = 0;
    let mut last_rejection_report = Instant::now() - Duration::from_secs(1);
    let mut last_status = Instant::now() - STATUS_PERIOD;
    while !signals::stop_requested() {
        // Local messages wake us; Zenoh's arrivals wait at most this long.
        wake.wait(Duration::from_millis(1));
        let state = link.state();
        if let Some(m) = modes.as_mut() {
            while let Some(c) = m.try_recv()? {
                mode = Some(c.mode);
            }
        }
        let mut pump = Pump {
            bus,
            key: &key,
            link: &state,
            skew_ns,
            now_ns: now_ns(),
            max_age_ns,
            commands_allowed: modes.is_none() || mode == Some(Mode::Policy),
            counters: &mut counters,
        };
        if state.up && !was.up {
            tracing::info!(
                "bridge `{name}`: link up to `{}` (round trip {:.1} ms, its clock {:+.3} s from ours)",
                state.peer,
                state.rtt_ns.unwrap_or(0) as f64 / 1e6,
                state.offset_ns as f64 / 1e9
            );
            for r in &mut routes {
                r.link_up(&mut pump)?;
            }
        } else if !state.up && was.up {
            match &state.closed {
                Some(why) => tracing::warn!("bridge `{name}`: link down: {why}"),
                None => tracing::warn!(
                    "bridge `{name}`: link down: `{}` did not answer for {:.0} ms",
                    was.peer,
                    spec.link_timeout_ms
                ),
            }
        }
        if state.refused.is_some() && state.refused != was.refused {
            tracing::error!("bridge `{name}`: refused by its peer: {}", state.refused.as_deref().unwrap_or(""));
        }
        for r in &mut routes {
            r.pump(&mut pump)?;
        }
        // At most once a second: a peer with the wrong key sends all the time.
        if counters.rejected > reported_rejections && last_rejection_report.elapsed() >= Duration::from_secs(1) {
            last_rejection_report = Instant::now();
            tracing::error!(
                "bridge `{name}`: dropped {} sample(s) from the link: {}",
                counters.rejected - reported_rejections,
                counters.last_rejection.as_deref().unwrap_or("")
            );
            reported_rejections = counters.rejected;
        }
        if last_status.elapsed() >= STATUS_PERIOD {
            last_status = Instant::now();
            for r in &routes {
                r.update_connections()?;
            }
            status_out.publish(status(&state, &counters, spec))?;
        }
        was = state;
    }
    link.close("its run stopped");
    let round_trips = link.round_trips();
    let rtt = round_trips.summary();
    tracing::info!(
        "bridge `{name}`: sent {} samples ({:.1} MB), received {} ({:.1} MB), {} stale, \
         {} commands outside policy mode, {} rejected; \
         ping round trip p50 {:.2} ms, p99 {:.2} ms over {} pings",
        counters.sent,
        counters.bytes_out as f64 / 1e6,
        counters.received,
        counters.bytes_in as f64 / 1e6,
        counters.stale,
        counters.outside_policy,
        counters.rejected,
        rtt.p50 / 1e3,
        rtt.p99 / 1e3,
        round_trips.len()
    );
    Ok(())
}

fn status(state: &LinkState, c: &Counters, spec: &BridgeSpec) -> BridgeStatus {
    let why = match (&state.refused, &state.closed, state.up) {
        (Some(r), _, _) => r.clone(),
        (None, _, true) => String::new(),
        (None, Some(c), false) => c.clone(),
        (None, None, false) if state.peer.is_empty() => "no peer has answered yet".into(),
        (None, None, false) => format!("no answer for {:.0} ms", spec.link_timeout_ms),
    };
    let mut s = BridgeStatus::new(state.up, &state.peer, &why);
    s.refused = state.refused.is_some() as u32;
    s.rtt_us = state.rtt_ns.map_or(0, |r| (r / 1000).min(u32::MAX as u64) as u32);
    s.offset_ns = state.offset_ns;
    s.sent = c.sent;
    s.received = c.received;
    s.bytes_out = c.bytes_out;
    s.bytes_in = c.bytes_in;
    s.stale = c.stale;
    s.rejected = c.rejected;
    s.quiet_ms =
        c.last_command_ns.map_or(u32::MAX, |t| (now_ns().saturating_sub(t) / 1_000_000).min(u32::MAX as u64) as u32);
    s
}
