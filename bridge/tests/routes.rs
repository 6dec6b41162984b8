//! Routes between a real iceoryx2 bus and Zenoh (one process): what an
//! imported arm command must pass before it reaches the arms, and what an
//! exported state does for a peer that listens late.

use std::time::{Duration, Instant};

use foresight_bridge::auth::AccessKey;
use foresight_bridge::link::LinkState;
use foresight_bridge::routes::{Counters, Pump, Route, RouteMaker};
use foresight_bridge::wire::{self, Body};
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{ArmCommand, ControlMode, Mode, SimStatus};
use foresight_runtime::setup::FrameCodec;
use zenoh::Wait;

/// A bus of the test's own and a Zenoh session that finds no one by scouting.
fn bus_and_session(test: &str) -> (Bus, zenoh::Session) {
    let bus = Bus::open(&format!("br{}-{test}", std::process::id() % 100_000), "test").unwrap();
    let mut c = zenoh::Config::default();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    (bus, zenoh::open(c).wait().unwrap())
}

fn route_maker<'a>(bus: &'a Bus, session: &'a zenoh::Session, prefix: &'a str) -> RouteMaker<'a> {
    RouteMaker { bus, session, prefix, codec: FrameCodec::Raw, jpeg_quality: 85, lockstep: false }
}

/// One pass over `routes`, this side in policy mode or not (`allowed`).
fn pump_once(
    routes: &mut [Box<dyn Route>],
    bus: &Bus,
    key: &AccessKey,
    link: &LinkState,
    allowed: bool,
    counters: &mut Counters,
) {
    let mut p = Pump {
        bus,
        key,
        link,
        skew_ns: 0,
        now_ns: now_ns(),
        max_age_ns: 100_000_000,
        commands_allowed: allowed,
        counters,
    };
    for r in routes.iter_mut() {
        r.pump(&mut p).unwrap();
    }
}

/// Passes over `routes` for `ms`, this side in policy mode, as a bridge's loop makes them.
fn pump_for(
    ms: u64,
    routes: &mut [Box<dyn Route>],
    bus: &Bus,
    key: &AccessKey,
    link: &LinkState,
    counters: &mut Counters,
) {
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(ms) {
        pump_once(routes, bus, key, link, true, counters);
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The messages a Zenoh subscriber has received so far.
fn received<T: foresight_runtime::msg::Message>(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) -> Vec<T> {
    sub.drain().map(|s| wire::decode_message(&s.payload().to_bytes()).unwrap()).collect()
}

#[test]
fn an_imported_command_reaches_the_arm_only_fresh_signed_and_in_policy_mode() {
    let (bus, session) = bus_and_session("cmd");
    let maker = route_maker(&bus, &session, "foresight/rt");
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
            pump_once(std::slice::from_mut(&mut route), &bus, &key, &link, allowed, counters);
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

#[test]
fn a_state_put_before_the_peer_listened_is_sent_again_once_it_does_and_a_command_is_not() {
    let (bus, session) = bus_and_session("late");
    let maker = route_maker(&bus, &session, "foresight/late");
    let mut routes = [maker.export(topic::SIM_STATUS).unwrap(), maker.export(&topic::arm_command("left")).unwrap()];
    let mut status_out = bus.publisher::<SimStatus>(topic::SIM_STATUS).unwrap();
    let mut command_out = bus.publisher::<ArmCommand>(&topic::arm_command("left")).unwrap();
    let key = AccessKey::new(None);
    let link = LinkState { up: true, peer: "host".into(), ..Default::default() };
    let mut counters = Counters::default();
    let status = |step| SimStatus {
        header: Default::default(),
        episode: 0,
        seed: 9,
        step,
        reward: 0,
        max_reward: 0,
        success: 0,
        realtime_factor: 1.0,
    };
    // A lockstep sim's first status, and a command, while nobody listens.
    status_out.publish(status(0)).unwrap();
    command_out.publish(ArmCommand::position_target(&[0.5])).unwrap();
    pump_for(100, &mut routes, &bus, &key, &link, &mut counters);
    assert_eq!(counters.sent, 2, "{counters:?}");

    let statuses = session.declare_subscriber("foresight/late/sim/status").wait().unwrap();
    let commands = session.declare_subscriber("foresight/late/arm/left/command").wait().unwrap();
    pump_for(300, &mut routes, &bus, &key, &link, &mut counters);
    let got: Vec<SimStatus> = received(&statuses);
    assert_eq!(got.len(), 1, "sent again exactly once: {got:?}");
    assert_eq!((got[0].episode, got[0].seed), (0, 9));
    assert!(commands.drain().next().is_none(), "a command is meant for its time only");
    // Delivered now: the next status goes once, as any other.
    status_out.publish(status(1)).unwrap();
    pump_for(100, &mut routes, &bus, &key, &link, &mut counters);
    let got: Vec<SimStatus> = received(&statuses);
    assert_eq!(got.iter().map(|s| s.step).collect::<Vec<_>>(), [1]);
}

#[test]
fn an_imported_mode_reaches_a_node_that_subscribes_after_it_was_relayed() {
    let (bus, session) = bus_and_session("mode");
    let maker = route_maker(&bus, &session, "foresight/md");
    let mut route = maker.import(topic::CONTROL_MODE).unwrap();
    let zpub = session.declare_publisher("foresight/md/control/mode").wait().unwrap();
    let key = AccessKey::new(None);
    let link = LinkState { up: true, peer: "ws".into(), ..Default::default() };
    let mut counters = Counters::default();
    std::thread::sleep(Duration::from_millis(100));
    zpub.put(key.sign(wire::encode(Body::Message, &ControlMode::new(Mode::Policy, "run started"), &[])))
        .wait()
        .unwrap();
    let start = Instant::now();
    while counters.received == 0 {
        assert!(start.elapsed() < Duration::from_secs(5), "{counters:?}");
        pump_once(std::slice::from_mut(&mut route), &bus, &key, &link, true, &mut counters);
        std::thread::sleep(Duration::from_millis(2));
    }
    // The policy node starts now, after the only mode message went by.
    let mut late = bus.subscriber::<ControlMode>(topic::CONTROL_MODE).unwrap();
    assert!(late.try_recv().unwrap().is_none(), "nothing before the publisher connects it");
    route.update_connections().unwrap();
    assert_eq!(late.try_recv().unwrap().map(|m| m.mode), Some(Mode::Policy));
}

#[test]
fn a_bridge_started_after_the_policy_sent_a_command_does_not_send_it_but_does_send_the_last_state() {
    let (bus, session) = bus_and_session("restart");
    // The policy and the sim went on while the bridge was down (killed, restarting).
    let mut command_out = bus.publisher::<ArmCommand>(&topic::arm_command("left")).unwrap();
    let mut mode_out = bus.publisher::<ControlMode>(topic::CONTROL_MODE).unwrap();
    command_out.publish(ArmCommand::position_target(&[0.5])).unwrap();
    mode_out.publish(ControlMode::new(Mode::Hold, "link lost")).unwrap();
    let commands = session.declare_subscriber("foresight/restart/arm/left/command").wait().unwrap();
    let modes = session.declare_subscriber("foresight/restart/control/mode").wait().unwrap();
    let maker = route_maker(&bus, &session, "foresight/restart");
    let mut routes = [maker.export(&topic::arm_command("left")).unwrap(), maker.export(topic::CONTROL_MODE).unwrap()];
    let (key, mut counters) = (AccessKey::new(None), Counters::default());
    let link = LinkState { up: true, peer: "ws".into(), ..Default::default() };
    // As the console and the policy node do: late subscribers get the history, if they asked for it.
    mode_out.update_connections().unwrap();
    command_out.update_connections().unwrap();
    pump_for(300, &mut routes, &bus, &key, &link, &mut counters);
    let got: Vec<ControlMode> = received(&modes);
    assert!(!got.is_empty() && got.iter().all(|m| m.mode == Mode::Hold), "the last mode goes: {got:?}");
    assert!(commands.drain().next().is_none(), "the command before the start stays behind");
    // A command sent now goes, once.
    command_out.publish(ArmCommand::position_target(&[0.7])).unwrap();
    pump_for(200, &mut routes, &bus, &key, &link, &mut counters);
    let got: Vec<ArmCommand> = received(&commands);
    assert_eq!(got.iter().map(|c| c.position[0]).collect::<Vec<_>>(), [0.7]);
}
