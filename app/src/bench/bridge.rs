//! `foresight bench bridge`: what crossing to another host costs, measured
//! over Zenoh on localhost TCP between two sessions in this process, with
//! the bridge's own wire format, signature and frame codec.
//!
//! - Camera frames at 480×640, 30 fps, raw and JPEG: capture → decoded on
//!   the other side (encode, sign, send, verify, decode), and bytes per frame.
//! - Action chunks (the bus message, 128 × 16 floats): send → received.
//! - Observation → chunk across the link: a frame goes out as JPEG, the
//!   other side decodes it and answers with a chunk at once; the round trip
//!   is what a remote policy adds to its inference.
//! - What the measured bytes take on a 1 Gbit/s LAN and on Wi-Fi.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use foresight_bridge::auth::AccessKey;
use foresight_bridge::codec;
use foresight_bridge::wire::{self, Body};
use foresight_bridge::zenoh::{self, Wait};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{ActionChunk, FrameHeader, PixelFormat};
use foresight_runtime::setup::FrameCodec;
use foresight_runtime::stats::percentile;
use serde::Serialize;

const W: u32 = 640;
const H: u32 = 480;
const FPS: f64 = 30.0;
/// Links the bytes are scaled to, bit/s: wired LAN, and what 802.11ac gives one client in practice.
const LINKS: [(&str, f64); 2] = [("1 Gbit/s LAN", 1e9), ("Wi-Fi (200 Mbit/s)", 200e6)];

#[derive(Debug, Serialize)]
struct OverLink {
    link: &'static str,
    /// Time the bytes take on the wire, ms.
    transfer_ms: f64,
    /// Share of the link at the stream's rate.
    utilisation: f64,
}

#[derive(Debug, Serialize)]
struct Stream {
    what: String,
    messages: usize,
    bytes_per_message: f64,
    mbit_per_s: f64,
    p50_ms: f64,
    p99_ms: f64,
    over: Vec<OverLink>,
}

#[derive(Debug, Serialize)]
struct BridgeBench {
    cpu: String,
    transport: &'static str,
    streams: Vec<Stream>,
}

fn session(listen: Option<u16>, connect: Option<u16>) -> Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let set =
        |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("{k}: {e}"));
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "open/return_conditions/connect_scouted", "false".into())?;
    if let Some(p) = listen {
        set(&mut c, "listen/endpoints", format!("[\"tcp/127.0.0.1:{p}\"]"))?;
    }
    if let Some(p) = connect {
        set(&mut c, "connect/endpoints", format!("[\"tcp/127.0.0.1:{p}\"]"))?;
    }
    zenoh::open(c).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// A camera-like picture: smooth gradients with sensor noise (so its JPEG is
/// camera-sized; the sim's frames compress further).
fn picture(k: u32) -> Vec<u8> {
    let mut rng: u32 = 0x9e37_79b9 ^ k;
    let mut v = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H {
        for x in 0..W {
            for c in 0..3 {
                rng ^= rng << 13;
                rng ^= rng >> 17;
                rng ^= rng << 5;
                let base = match c {
                    0 => x * 255 / W,
                    1 => y * 255 / H,
                    _ => ((x + y + k * 4) % 256) / 2 + 60,
                };
                let noise = (rng % 13) as i32 - 6;
                v.push((base as i32 + noise).clamp(0, 255) as u8);
            }
        }
    }
    v
}

fn stream(what: String, latencies_ms: &mut [f64], bytes: &[usize], rate_hz: f64) -> Stream {
    latencies_ms.sort_by(f64::total_cmp);
    let per = bytes.iter().sum::<usize>() as f64 / bytes.len().max(1) as f64;
    Stream {
        what,
        messages: latencies_ms.len(),
        bytes_per_message: per,
        mbit_per_s: per * 8.0 * rate_hz / 1e6,
        p50_ms: percentile(latencies_ms, 0.5),
        p99_ms: percentile(latencies_ms, 0.99),
        over: LINKS
            .iter()
            .map(|&(link, bps)| OverLink {
                link,
                transfer_ms: per * 8.0 / bps * 1e3,
                utilisation: per * 8.0 * rate_hz / bps,
            })
            .collect(),
    }
}

type Arrivals = Arc<Mutex<Vec<(u64, u64)>>>;

/// Frames at 30 fps for `seconds`: capture → decoded on the far side.
fn frames(a: &zenoh::Session, b: &zenoh::Session, codec: FrameCodec, seconds: f64, key: &AccessKey) -> Result<Stream> {
    let topic = format!("bench/frames/{codec:?}");
    let arrivals: Arrivals = Arc::default();
    let (sink, k) = (arrivals.clone(), key.clone());
    let _sub = b
        .declare_subscriber(&topic)
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            let Ok(signed) = k.verify(&bytes) else { return };
            if let Ok((h, _rgb)) = codec::decode_frame(signed) {
                sink.lock().unwrap().push((h.header.timestamp_ns, now_ns()));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let zpub = a
        .declare_publisher(topic)
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .express(true)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    std::thread::sleep(Duration::from_millis(300));
    let pictures: Vec<Vec<u8>> = (0..8).map(picture).collect();
    let n = (seconds * FPS) as usize;
    let mut sizes = Vec::with_capacity(n);
    let start = Instant::now();
    for i in 0..n {
        let due = start + Duration::from_secs_f64(i as f64 / FPS);
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        let mut h = FrameHeader::new(W, H, PixelFormat::Rgb8);
        h.header.timestamp_ns = now_ns();
        h.header.sequence = i as u64;
        let sample = key.sign(codec::encode_frame(&h, &pictures[i % pictures.len()], codec, 90)?);
        sizes.push(sample.len());
        zpub.put(sample).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    std::thread::sleep(Duration::from_millis(500));
    let got = arrivals.lock().unwrap().clone();
    let mut ms = latencies(&arrivals);
    let what = match codec {
        FrameCodec::Raw => "frame 480×640 RGB, raw".to_string(),
        FrameCodec::Jpeg => "frame 480×640 RGB, JPEG q90".to_string(),
    };
    if got.len() < n {
        tracing::warn!("{what}: {} of {n} frames arrived (newest-only drops the rest)", got.len());
    }
    Ok(stream(what, &mut ms, &sizes, FPS))
}

/// Chunks at 50 Hz, send → received, one way.
fn chunks(a: &zenoh::Session, b: &zenoh::Session, n: usize, key: &AccessKey) -> Result<Stream> {
    let topic = "bench/chunk";
    let arrivals: Arrivals = Arc::default();
    let _sub = chunk_arrivals(b, topic, &arrivals, key)?;
    let zpub = a.declare_publisher(topic).express(true).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    std::thread::sleep(Duration::from_millis(300));
    let rate = 50.0;
    let mut sizes = Vec::with_capacity(n);
    for i in 0..n {
        std::thread::sleep(Duration::from_secs_f64(1.0 / rate));
        let mut c = ActionChunk { horizon: 100, action_dim: 14, ..Default::default() };
        c.header.timestamp_ns = now_ns();
        c.header.sequence = i as u64;
        let sample = key.sign(wire::encode(Body::Message, &c, &[]));
        sizes.push(sample.len());
        zpub.put(sample).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    std::thread::sleep(Duration::from_millis(300));
    let mut ms = latencies(&arrivals);
    Ok(stream("action chunk (128 × 16 floats), one way".into(), &mut ms, &sizes, rate))
}

fn decode_chunk(b: &[u8]) -> Result<ActionChunk, String> {
    wire::decode_message::<ActionChunk>(b).map_err(|e| e.to_string())
}

/// Records (the chunk's timestamp, its arrival) for every signed chunk on `topic`.
fn chunk_arrivals(
    on: &zenoh::Session,
    topic: &'static str,
    arrivals: &Arrivals,
    key: &AccessKey,
) -> Result<zenoh::pubsub::Subscriber<()>> {
    let (sink, k) = (arrivals.clone(), key.clone());
    on.declare_subscriber(topic)
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            if let Ok(c) = k.verify(&bytes).map_err(|e| e.to_string()).and_then(decode_chunk) {
                sink.lock().unwrap().push((c.header.timestamp_ns, now_ns()));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))
}

fn latencies(arrivals: &Arrivals) -> Vec<f64> {
    arrivals.lock().unwrap().iter().map(|(t0, t1)| t1.saturating_sub(*t0) as f64 / 1e6).collect()
}

/// What a remote policy adds to its inference, 10 times a second: the
/// observation's frame is JPEG-encoded and sent, decoded on the far side,
/// which answers at once with a chunk; capture → chunk back.
fn observation_to_chunk(a: &zenoh::Session, b: &zenoh::Session, n: usize, key: &AccessKey) -> Result<Stream> {
    let (there, back) = ("bench/observation", "bench/answer");
    let arrivals: Arrivals = Arc::default();
    let reply = Arc::new(b.declare_publisher(back).express(true).wait().map_err(|e| anyhow::anyhow!("{e}"))?);
    let k = key.clone();
    let _far = b
        .declare_subscriber(there)
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            let Ok(signed) = k.verify(&bytes) else { return };
            let Ok((h, _rgb)) = codec::decode_frame(signed) else { return };
            let mut c = ActionChunk { horizon: 100, action_dim: 14, ..Default::default() };
            c.header.timestamp_ns = h.header.timestamp_ns;
            let _ = reply.put(k.sign(wire::encode(Body::Message, &c, &[]))).wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let _near = chunk_arrivals(a, back, &arrivals, key)?;
    let zpub = a.declare_publisher(there).express(true).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    std::thread::sleep(Duration::from_millis(300));
    let rate = 10.0;
    let rgb = picture(1);
    let mut sizes = Vec::with_capacity(n);
    for i in 0..n {
        std::thread::sleep(Duration::from_secs_f64(1.0 / rate));
        let mut h = FrameHeader::new(W, H, PixelFormat::Rgb8);
        h.header.timestamp_ns = now_ns();
        h.header.sequence = i as u64;
        let sample = key.sign(codec::encode_frame(&h, &rgb, FrameCodec::Jpeg, 90)?);
        sizes.push(sample.len());
        zpub.put(sample).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    std::thread::sleep(Duration::from_millis(300));
    let mut ms = latencies(&arrivals);
    Ok(stream("observation (JPEG frame) → chunk back, round trip".into(), &mut ms, &sizes, rate))
}

pub fn run(json: bool, seconds: f64) -> Result<()> {
    let (a, port) = foresight_runtime::local_port::on_free_local_port(|port| session(Some(port), None))
        .map_err(|e| anyhow::anyhow!("the listening bridge on localhost: {e}"))?;
    let b = session(None, Some(port))?;
    let key = AccessKey::new(Some("bench-key"));
    std::thread::sleep(Duration::from_millis(500));
    let n = (seconds * 50.0) as usize;
    let streams = vec![
        frames(&a, &b, FrameCodec::Raw, seconds, &key)?,
        frames(&a, &b, FrameCodec::Jpeg, seconds, &key)?,
        chunks(&a, &b, n, &key)?,
        observation_to_chunk(&a, &b, (seconds * 10.0) as usize, &key)?,
    ];
    let result = BridgeBench {
        cpu: crate::bench::policy::cpu_model(),
        transport: "Zenoh peer ↔ peer, TCP on localhost, samples signed (HMAC-SHA256)",
        streams,
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&result)?);
        return Ok(());
    }
    println!("bridge over {} on {}", result.transport, result.cpu);
    for s in &result.streams {
        println!(
            "  {:<56} {:>5} msgs {:>9.0} B {:>7.1} Mbit/s  p50 {:>6.2} ms  p99 {:>6.2} ms",
            s.what, s.messages, s.bytes_per_message, s.mbit_per_s, s.p50_ms, s.p99_ms
        );
        for o in &s.over {
            println!(
                "      on {:<20} {:>7.2} ms on the wire, {:>5.1} % of the link",
                o.link,
                o.transfer_ms,
                100.0 * o.utilisation
            );
        }
    }
    Ok(())
}
