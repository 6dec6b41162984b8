//! The bus through real iceoryx2 shared memory (one process, two ports).

use foresight_runtime::bus::{self, topic, Bus};
use foresight_runtime::msg::{ArmCommand, ArmState, ControlMode, FrameHeader, Mode, PixelFormat};
use std::time::Duration;

fn setup_name(test: &str) -> String {
    format!("bt{}-{test}", std::process::id() % 100_000)
}

#[test]
fn service_names_live_under_the_setup() {
    assert_eq!(bus::service_name("rig", &topic::arm_state("left")), "foresight/rig/arm/left/state");
    assert_eq!(bus::service_name("rig", &topic::camera_frame("top")), "foresight/rig/camera/top/frame");
    assert_eq!(bus::service_name("rig", topic::POLICY_CHUNK), "foresight/rig/policy/chunk");
    assert_eq!(bus::service_name("rig", topic::CONTROL_MODE), "foresight/rig/control/mode");
    assert_eq!(bus::world_id("rig").len(), 8);
    assert_ne!(bus::world_id("rig"), bus::world_id("rig2"));
    assert_eq!(bus::shm_prefix("rig"), format!("fs{}_", bus::world_id("rig")));
}

#[test]
fn the_longest_setup_name_still_gets_a_working_bus() {
    // iceoryx2 puts Unix socket paths under its root; they must stay short.
    let name = format!("{:x<32}", setup_name("long"));
    assert_eq!(name.len(), 32);
    let bus = Bus::open(&name, "test").unwrap();
    let _listener = bus.wake_listener().unwrap();
    let mut p = bus.publisher::<ArmState>(&topic::arm_state("a-very-long-arm-name-of-32-chars")).unwrap();
    p.publish(ArmState::new(&[0.0])).unwrap();
    drop((p, _listener, bus));
    bus::remove_stale(&name).unwrap();
}

#[test]
fn messages_arrive_stamped_and_in_order() {
    let name = setup_name("order");
    let bus = Bus::open(&name, "test").unwrap();
    let mut sub = bus.subscriber::<ArmState>(&topic::arm_state("left")).unwrap();
    let mut publ = bus.publisher::<ArmState>(&topic::arm_state("left")).unwrap();
    for k in 0..5 {
        publ.publish(ArmState::new(&[k as f32, 0.5])).unwrap();
    }
    let got: Vec<ArmState> = std::iter::from_fn(|| sub.try_recv().unwrap()).collect();
    assert_eq!(got.len(), 5);
    for (k, s) in got.iter().enumerate() {
        assert_eq!(s.header.sequence, k as u64);
        assert_eq!(s.positions(), &[k as f32, 0.5]);
        assert!(s.header.publish_ns > 0 && s.header.timestamp_ns == s.header.publish_ns);
    }
    assert_eq!(sub.stats().messages, 5);
    assert_eq!(sub.stats().drops(), 0);
    drop((sub, publ, bus));
    bus::remove_stale(&name).unwrap();
}

#[test]
fn a_slow_subscriber_counts_what_it_lost() {
    let name = setup_name("drops");
    let bus = Bus::open(&name, "test").unwrap();
    let mut sub = bus.subscriber::<ArmCommand>(&topic::arm_command("left")).unwrap();
    let mut publ = bus.publisher::<ArmCommand>(&topic::arm_command("left")).unwrap();
    publ.publish(ArmCommand::hold()).unwrap();
    assert_eq!(sub.try_recv().unwrap().unwrap().header.sequence, 0);
    // The queue holds Qos::MESSAGES.buffer samples; older ones are overwritten.
    let buffer = bus::Qos::MESSAGES.buffer as u64;
    for _ in 0..buffer + 10 {
        publ.publish(ArmCommand::hold()).unwrap();
    }
    let received = std::iter::from_fn(|| sub.try_recv().unwrap()).count() as u64;
    assert_eq!(received, buffer);
    assert_eq!(sub.stats().drops(), 10);
    assert_eq!(sub.stats().messages, buffer + 1);
    drop((sub, publ, bus));
    bus::remove_stale(&name).unwrap();
}

#[test]
fn frames_are_written_and_read_in_place() {
    let name = setup_name("frames");
    let bus = Bus::open(&name, "test").unwrap();
    let mut sub = bus.slice_subscriber::<FrameHeader>(&topic::camera_frame("top")).unwrap();
    let mut publ = bus.slice_publisher::<FrameHeader>(&topic::camera_frame("top"), 64 * 48 * 3).unwrap();
    let header = FrameHeader::new(64, 48, PixelFormat::Rgb8);
    publ.publish_with(header, header.payload_len(), |buf| {
        for (i, b) in buf.iter_mut().enumerate() {
            *b = (i % 251) as u8;
        }
    })
    .unwrap();
    let frame = sub.try_recv().unwrap().expect("a frame");
    assert_eq!((frame.header().width, frame.header().height), (64, 48));
    assert_eq!(frame.header().format, PixelFormat::Rgb8);
    assert_eq!(frame.bytes().len(), 64 * 48 * 3);
    assert!(frame.bytes().iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
    drop(frame);
    drop((sub, publ, bus));
    bus::remove_stale(&name).unwrap();
}

#[test]
fn a_late_subscriber_gets_the_current_mode_and_wakes_on_news() {
    let name = setup_name("mode");
    let bus = Bus::open(&name, "test").unwrap();
    let mut publ = bus.publisher::<ControlMode>(topic::CONTROL_MODE).unwrap();
    publ.publish(ControlMode::new(Mode::Hold, "start")).unwrap();
    let mut sub = bus.subscriber::<ControlMode>(topic::CONTROL_MODE).unwrap();
    publ.update_connections().unwrap();
    let m = sub.try_recv().unwrap().expect("history delivers the last mode");
    assert_eq!((m.mode, m.reason()), (Mode::Hold, "start"));

    let wake = bus.wake_listener().unwrap();
    let t0 = std::time::Instant::now();
    wake.wait(Duration::from_millis(50));
    assert!(t0.elapsed() >= Duration::from_millis(40), "nothing sent: waits for the timeout");
    publ.publish(ControlMode::new(Mode::EStop, "key")).unwrap();
    let t0 = std::time::Instant::now();
    wake.wait(Duration::from_secs(5));
    assert!(t0.elapsed() < Duration::from_secs(1), "a send wakes the listener");
    assert_eq!(sub.try_recv().unwrap().unwrap().mode, Mode::EStop);
    drop((sub, publ, wake, bus));
    bus::remove_stale(&name).unwrap();
}

#[test]
fn stale_resources_are_removed() {
    let name = setup_name("stale");
    {
        let bus = Bus::open(&name, "test").unwrap();
        let mut p = bus.publisher::<ArmState>(&topic::arm_state("x")).unwrap();
        p.publish(ArmState::new(&[0.0])).unwrap();
        assert!(!bus::shm_files(&name).is_empty());
        // Simulate a crash: the process "dies" without cleaning up.
        std::mem::forget(p);
        std::mem::forget(bus);
    }
    assert!(!bus::shm_files(&name).is_empty());
    let removed = bus::remove_stale(&name).unwrap();
    assert!(removed.shm_files > 0 && removed.root_dir);
    assert!(bus::shm_files(&name).is_empty());
    // And the setup's bus works again afterwards.
    let bus = Bus::open(&name, "again").unwrap();
    let mut p = bus.publisher::<ArmState>(&topic::arm_state("x")).unwrap();
    let mut s = bus.subscriber::<ArmState>(&topic::arm_state("x")).unwrap();
    p.publish(ArmState::new(&[1.0])).unwrap();
    assert_eq!(s.try_recv().unwrap().unwrap().positions(), &[1.0]);
    drop((p, s, bus));
    bus::remove_stale(&name).unwrap();
}

#[test]
fn too_little_shared_memory_is_a_clear_error() {
    let e = bus::check_shm_room("camera `top`", u64::MAX / 2).unwrap_err().to_string();
    assert!(e.contains("shared memory too small: camera `top` needs about"), "{e}");
    assert!(e.contains("/dev/shm has") && e.contains("remount"), "{e}");
}
