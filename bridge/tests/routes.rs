//! Routes between a real iceoryx2 bus and Zenoh (one process): what an
//! imported arm command must pass before it reaches the arms.

use std::time::{Duration, Instant};

use foresight_bridge::auth::AccessKey;
use foresight_bridge::link::LinkState;
use foresight_bridge::routes::{Counters, Pump, RouteMaker};
use foresight_bridge::wire::{self, Body};
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::ArmCommand;
use foresight_runtime::setup::FrameCodec;
use zenoh::Wait;

#[test]
fn an_imported_command_reaches_the_arm_only_fresh_signed_and_in_policy_mode() {
    let name = format!("br{}-cmd", std::process::id() % 100_000);
    let bus = Bus::open(&name, "test").unwrap();
    let mut c = zenoh::Config::default();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let session = zenoh::open(c).wait().unwrap();
    let maker =
        RouteMaker { bus: &bus, session: &session, prefix: "foresight/rt", codec: FrameCodec::Jpeg, jpeg_quality: 85 };
    let mut route = maker.import(&topic::arm_command("left")).unwrap();
    let mut arm = bus.subscriber::<ArmCommand>(&topic::arm_command("left")).unwrap();
    let zpub = session.declare_publisher("foresight/rt/arm/left/command").wait().unwrap();
    let key = AccessKey::new(Some("k"));
    // The peer's clock is 3 s ahead; the link knows it.
    let link = LinkState { up: true, peer: "host".into(), offset_ns: 3_000_000_000, ..Default::default() };
    let mut counters = Counters::default();
    let send = |age_ms: u64, signer: &AccessKey| {
        let mut cmd = ArmCommand::position_target(&[0.25]);
        cmd.header.timestamp_ns = now_ns() + 3_000_000_000 - age_ms * 1_000_000;
        zpub.put(signer.sign(wire::encode(Body::Message, &cmd, &[]))).wait().unwrap();
    };
    let mut pump_until = |allowed: bool, counters: &mut Counters, seen: &dyn Fn(&Counters) -> bool| {
        let start = Instant::now();
        while !seen(counters) {
            assert!(start.elapsed() < Duration::from_secs(5), "{counters:?}");
            let mut p = Pump {
                bus: &bus,
                key: &key,
                link: &link,
                skew_ns: 0,
                now_ns: now_ns(),
                max_age_ns: 100_000_000,
                commands_allowed: allowed,
                counters,
            };
            route.pump(&mut p).unwrap();
            std::thread::sleep(Duration::from_millis(2));
        }
    };
    std::thread::sleep(Duration::from_millis(100));

    // Fresh, signed, policy mode: it reaches the arm with its time in our clock.
    send(5, &key);
    pump_until(true, &mut counters, &|c| c.received == 1);
    let got = arm.try_recv().unwrap().expect("relayed");
    assert_eq!(got.positions(), &[0.25]);
    let age_ms = now_ns().saturating_sub(got.header.timestamp_ns) as f64 / 1e6;
    assert!((4.0..1000.0).contains(&age_ms), "age {age_ms} ms: the offset was applied");
    // 300 ms old on arrival: dropped, counted.
    send(300, &key);
    pump_until(true, &mut counters, &|c| c.received == 2);
    assert_eq!(counters.stale, 1);
    // Held on this side: commands still on the way do not move the arm.
    send(5, &key);
    pump_until(false, &mut counters, &|c| c.received == 3);
    assert_eq!(counters.outside_policy, 1);
    // Signed with another key: rejected with the reason.
    send(5, &AccessKey::new(Some("guess")));
    pump_until(true, &mut counters, &|c| c.received == 4);
    assert_eq!(counters.rejected, 1);
    assert!(counters.last_rejection.as_deref().unwrap().contains("different access key"));
    assert!(arm.try_recv().unwrap().is_none(), "nothing else reached the arm");
}
