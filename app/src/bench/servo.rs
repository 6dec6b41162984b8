//! `foresight bench servo`: one arm's control round trip over a serial servo
//! bus — a sync read of every joint's present position, then a sync write of
//! every goal — against a simulated chain behind a pty, for each protocol;
//! beside it, what the packets' bytes alone take on a real line at 1 and
//! 3 Mbps, which the pty (no baud rate) cannot show.

use std::time::Instant;

use anyhow::{Context, Result};
use foresight_drivers::servo::{dynamixel, feetech, Protocol, ServoBus, SimMotor, SimulatedChain};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct Wire {
    baud: u32,
    /// Request and replies at 10 bits a byte, no return delay.
    round_trip_us: f64,
    /// Both arms of a bimanual pair, each on its own adapter (as ALOHA's).
    max_loop_hz: f64,
}

#[derive(Debug, Serialize)]
struct ProtocolResult {
    protocol: Protocol,
    motors: usize,
    round_trips: usize,
    bytes_per_round_trip: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    /// One arm per bus: the loop rate the measured p99 allows.
    max_loop_hz_at_p99: f64,
    timeouts: u64,
    wire: Vec<Wire>,
}

fn bench(protocol: Protocol, round_trips: usize) -> Result<ProtocolResult> {
    // One arm: ALOHA's 7 XM430-class joints, or an SO-101's 6 STS3215s.
    let (motors, model) = match protocol {
        Protocol::Dynamixel => (7, dynamixel::model_named("XM430-W350").expect("known").number),
        Protocol::Feetech => (6, feetech::STS3215_MODEL_NUMBER),
    };
    let (present, goal) = (protocol.present_position(), protocol.goal_position());
    let ids: Vec<u8> = (1..=motors).collect();
    let chain = SimulatedChain::start(protocol, ids.iter().map(|&id| SimMotor::new(id, model, 2048.0)).collect())
        .context("starting the simulated chain")?;
    let mut bus = ServoBus::open(chain.path(), 1_000_000, protocol)?;
    let mut times = Vec::with_capacity(round_trips);
    let goals: Vec<(u8, i64)> = ids.iter().map(|&id| (id, 2048)).collect();
    let before = bus.counters();
    for _ in 0..round_trips {
        let t0 = Instant::now();
        bus.sync_read(present, &ids)?;
        bus.sync_write(goal, &goals)?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let after = bus.counters();
    times.sort_by(f64::total_cmp);
    let bytes = ((after.bytes_out + after.bytes_in - before.bytes_out - before.bytes_in) as usize) / round_trips;
    let wire = [1_000_000u32, 3_000_000]
        .iter()
        .map(|&baud| {
            let us = bytes as f64 * 10.0 / baud as f64 * 1e6;
            Wire { baud, round_trip_us: us, max_loop_hz: 1e6 / us }
        })
        .collect();
    let p99 = foresight_runtime::stats::percentile(&times, 0.99);
    Ok(ProtocolResult {
        protocol,
        motors: ids.len(),
        round_trips,
        bytes_per_round_trip: bytes,
        p50_us: foresight_runtime::stats::percentile(&times, 0.5),
        p99_us: p99,
        max_us: *times.last().unwrap_or(&0.0),
        max_loop_hz_at_p99: 1e6 / p99,
        timeouts: after.timeouts - before.timeouts,
        wire,
    })
}

pub fn run(json: bool, round_trips: usize) -> Result<()> {
    let round_trips = round_trips.max(1);
    let results = vec![bench(Protocol::Dynamixel, round_trips)?, bench(Protocol::Feetech, round_trips)?];
    if json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    for r in &results {
        println!(
            "{:?}: {} motors, sync read + sync write over a pty: p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs ({} round trips, {} timeouts); {:.0} Hz at p99",
            r.protocol, r.motors, r.p50_us, r.p99_us, r.max_us, r.round_trips, r.timeouts, r.max_loop_hz_at_p99
        );
        for w in &r.wire {
            println!(
                "  on a {:.0} Mbps line: {} bytes → {:.0} µs, at most {:.0} Hz per arm",
                w.baud as f64 / 1e6,
                r.bytes_per_round_trip,
                w.round_trip_us,
                w.max_loop_hz
            );
        }
    }
    Ok(())
}
