//! Two bridges' links in one process, over Zenoh on localhost TCP.

use std::time::{Duration, Instant};

use foresight_bridge::auth::AccessKey;
use foresight_bridge::link::{Link, LinkState};
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn session(listen: Option<u16>, connect: Option<u16>) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    if let Some(p) = listen {
        c.insert_json5("listen/endpoints", &format!("[\"tcp/127.0.0.1:{p}\"]")).unwrap();
    }
    if let Some(p) = connect {
        c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{p}\"]")).unwrap();
    }
    zenoh::open(c).wait().unwrap()
}

fn wait_for(link: &Link, what: impl Fn(&LinkState) -> bool) -> LinkState {
    let start = Instant::now();
    loop {
        let s = link.state();
        if what(&s) {
            return s;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "link never got there: {s:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_peer_with_the_key_is_up_and_its_clock_offset_is_measured() {
    let port = free_port();
    let (a, b) = (session(Some(port), None), session(None, Some(port)));
    let key = || AccessKey::new(Some("lab-key"));
    let skew = 5_000_000_000i64;
    let timeout = Duration::from_millis(500);
    let host = Link::start(&a, "foresight/t1", "host", key(), timeout, skew).unwrap();
    let ws = Link::start(&b, "foresight/t1", "ws", key(), timeout, 0).unwrap();
    let seen = wait_for(&ws, |s| s.up);
    assert_eq!(seen.peer, "host");
    // The host's clock reads 5 s ahead; the workstation measures that to within its round trip.
    let err = (seen.offset_ns - skew).unsigned_abs();
    assert!(err <= seen.rtt_ns.unwrap(), "offset {} ns, rtt {:?}", seen.offset_ns, seen.rtt_ns);
    // The skew is in what the host sends, not in how it reads the workstation.
    let back = wait_for(&host, |s| s.up);
    assert!(back.offset_ns.unsigned_abs() < 20_000_000, "{back:?}");
    // The peer goes away: the link is down within the timeout (and a ping period).
    drop(host);
    drop(a);
    let gone = Instant::now();
    wait_for(&ws, |s| !s.up);
    assert!(gone.elapsed() < timeout + Duration::from_millis(400), "{:?}", gone.elapsed());
}

#[test]
fn a_peer_with_another_key_is_refused_by_reason() {
    let port = free_port();
    let (a, b) = (session(Some(port), None), session(None, Some(port)));
    let timeout = Duration::from_millis(300);
    let _host = Link::start(&a, "foresight/t2", "host", AccessKey::new(Some("right")), timeout, 0).unwrap();
    let ws = Link::start(&b, "foresight/t2", "ws", AccessKey::new(Some("wrong")), timeout, 0).unwrap();
    let s = wait_for(&ws, |s| s.refused.is_some());
    assert!(!s.up);
    assert!(s.refused.as_deref().unwrap().contains("different access key"), "{s:?}");
    let no_key = Link::start(&b, "foresight/t2", "ws2", AccessKey::new(None), timeout, 0).unwrap();
    let s = wait_for(&no_key, |s| s.refused.is_some());
    assert!(s.refused.as_deref().unwrap().contains("requires an access key"), "{s:?}");
}
