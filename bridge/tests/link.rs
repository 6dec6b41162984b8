//! Two bridges' links in one process, over Zenoh on localhost TCP.

use std::time::{Duration, Instant};

use foresight_bridge::auth::AccessKey;
use foresight_bridge::link::{Link, LinkState};
use zenoh::Wait;

/// A session listening on a free localhost port, and that port.
fn listener() -> (zenoh::Session, u16) {
    foresight_runtime::local_port::on_free_local_port(|port| try_session(Some(port), None)).unwrap()
}

fn session(listen: Option<u16>, connect: Option<u16>) -> zenoh::Session {
    try_session(listen, connect).unwrap()
}

fn try_session(listen: Option<u16>, connect: Option<u16>) -> zenoh::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    if let Some(p) = listen {
        c.insert_json5("listen/endpoints", &format!("[\"tcp/127.0.0.1:{p}\"]")).unwrap();
    }
    if let Some(p) = connect {
        c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{p}\"]")).unwrap();
    }
    zenoh::open(c).wait()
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
    let (a, port) = listener();
    let b = session(None, Some(port));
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
    let (a, port) = listener();
    let b = session(None, Some(port));
    let timeout = Duration::from_millis(300);
    let _host = Link::start(&a, "foresight/t2", "host", AccessKey::new(Some("right")), timeout, 0).unwrap();
    let ws = Link::start(&b, "foresight/t2", "ws", AccessKey::new(Some("wrong")), timeout, 0).unwrap();
    let s = wait_for(&ws, |s| s.refused.is_some());
    assert!(!s.up);
    assert!(s.refused.as_deref().unwrap().contains("different access key"), "{s:?}");
    // The refusing peer goes quiet: the refusal stands, no answer clears it.
    drop(_host);
    std::thread::sleep(timeout * 3);
    let s = ws.state();
    assert!(s.refused.as_deref().is_some_and(|r| r.contains("different access key")) && !s.up, "{s:?}");
    let _host = Link::start(&a, "foresight/t2", "host", AccessKey::new(Some("right")), timeout, 0).unwrap();
    let no_key = Link::start(&b, "foresight/t2", "ws2", AccessKey::new(None), timeout, 0).unwrap();
    let s = wait_for(&no_key, |s| s.refused.is_some());
    assert!(s.refused.as_deref().unwrap().contains("requires an access key"), "{s:?}");
}

/// A CA and a certificate for `localhost` signed by it, made with openssl.
fn certificates(dir: &std::path::Path, ca: &str) {
    let run = |args: &[&str]| {
        let out = std::process::Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .expect("openssl (Debian: openssl)");
        assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    };
    run(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        &format!("{ca}.key"),
        "-out",
        &format!("{ca}.pem"),
        "-days",
        "1",
        "-subj",
        &format!("/CN={ca}"),
    ]);
    std::fs::write(dir.join("san.ext"), "subjectAltName=DNS:localhost\n").unwrap();
    run(&["req", "-newkey", "rsa:2048", "-nodes", "-keyout", "host.key", "-out", "host.csr", "-subj", "/CN=localhost"]);
    run(&[
        "x509",
        "-req",
        "-in",
        "host.csr",
        "-CA",
        &format!("{ca}.pem"),
        "-CAkey",
        &format!("{ca}.key"),
        "-CAcreateserial",
        "-out",
        "host.pem",
        "-days",
        "1",
        "-extfile",
        "san.ext",
    ]);
}

fn tls_setup(dir: &std::path::Path, name: &str, endpoint: &str, listen: bool) -> foresight_runtime::setup::Setup {
    let side = if listen { "listen" } else { "connect" };
    let text = format!(
        "name = \"{name}\"\n[[bridge]]\nname = \"b\"\n{side} = [\"{endpoint}\"]\nexport = [\"control/mode\"]\n\
         tls = {{ root_ca = \"ca.pem\", cert = \"host.pem\", key = \"host.key\" }}\n"
    );
    foresight_runtime::setup::Setup::parse(&text, &dir.join(format!("{name}.toml"))).unwrap()
}

#[test]
fn a_mutual_tls_link_comes_up_and_a_stranger_cannot_join() {
    let base = std::env::temp_dir().join(format!("foresight-tls-{}", std::process::id()));
    let (ours, theirs) = (base.join("ours"), base.join("theirs"));
    for (d, ca) in [(&ours, "ca"), (&theirs, "ca")] {
        std::fs::create_dir_all(d).unwrap();
        certificates(d, ca);
    }
    let (a, port) = foresight_runtime::local_port::on_free_local_port(|port| {
        let host = tls_setup(&ours, "host", &format!("tls/localhost:{port}"), true);
        foresight_bridge::session::open(&host, &host.bridge[0])
    })
    .unwrap();
    let endpoint = format!("tls/localhost:{port}");
    let ws = tls_setup(&ours, "ws", &endpoint, false);
    let b = foresight_bridge::session::open(&ws, &ws.bridge[0]).unwrap();
    let key = || AccessKey::new(Some("k"));
    let timeout = Duration::from_millis(500);
    let _l = Link::start(&a, "foresight/tls", "host", key(), timeout, 0).unwrap();
    let seen = wait_for(&Link::start(&b, "foresight/tls", "ws", key(), timeout, 0).unwrap(), |s| s.up);
    assert_eq!(seen.peer, "host");
    // Same names, another CA: the TLS handshake fails, so no ping is ever answered.
    let stranger = tls_setup(&theirs, "ws2", &endpoint, false);
    let c = foresight_bridge::session::open(&stranger, &stranger.bridge[0]).unwrap();
    let outsider = Link::start(&c, "foresight/tls", "ws2", key(), timeout, 0).unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let s = outsider.state();
    assert!(!s.up && s.peer.is_empty(), "{s:?}");
    drop((a, b, c));
    let _ = std::fs::remove_dir_all(&base);
}

fn client(connect: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{connect}\"]")).unwrap();
    zenoh::open(c).wait().unwrap()
}

#[test]
fn one_mesh_serves_several_workstations_each_under_its_own_prefix() {
    // Everyone meets at one listening peer; the key prefixes keep the pairs apart.
    let (hub, port) = listener();
    let (other, ws_b) = (session(None, Some(port)), client(port));
    let key = || AccessKey::new(Some("k"));
    let t = Duration::from_millis(500);
    let _host_a = Link::start(&hub, "foresight/ws-a", "host-for-a", key(), t, 0).unwrap();
    let _host_b = Link::start(&other, "foresight/ws-b", "host-for-b", key(), t, 0).unwrap();
    let ws_a = Link::start(&other, "foresight/ws-a", "ws-a", key(), t, 0).unwrap();
    let ws_b = Link::start(&ws_b, "foresight/ws-b", "ws-b", key(), t, 0).unwrap();
    assert_eq!(wait_for(&ws_a, |s| s.up).peer, "host-for-a");
    assert_eq!(wait_for(&ws_b, |s| s.up).peer, "host-for-b");
    // Some seconds on, each still hears only its own host.
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(ws_a.state().peer, "host-for-a");
    assert_eq!(ws_b.state().peer, "host-for-b");
}

#[test]
fn two_peers_answering_for_one_world_are_refused() {
    let (a, port) = listener();
    let (b, c) = (session(None, Some(port)), session(None, Some(port)));
    let key = || AccessKey::new(None);
    let t = Duration::from_millis(400);
    let _one = Link::start(&a, "foresight/w", "host-1", key(), t, 0).unwrap();
    let _two = Link::start(&b, "foresight/w", "host-2", key(), t, 0).unwrap();
    let ws = Link::start(&c, "foresight/w", "ws", key(), t, 0).unwrap();
    let s = wait_for(&ws, |s| s.refused.as_deref().is_some_and(|r| r.contains("two bridges answer")));
    assert!(!s.up, "{s:?}");
}

#[test]
fn a_peer_that_closes_says_so_and_the_link_is_down_at_once() {
    let (a, port) = listener();
    let b = session(None, Some(port));
    let key = || AccessKey::new(Some("k"));
    // A long timeout: only the goodbye can bring the link down this fast.
    let t = Duration::from_secs(5);
    let host = Link::start(&a, "foresight/bye", "host", key(), t, 0).unwrap();
    let ws = Link::start(&b, "foresight/bye", "ws", key(), t, 0).unwrap();
    wait_for(&ws, |s| s.up);
    host.close("its run stopped");
    let closed = Instant::now();
    let s = wait_for(&ws, |s| !s.up);
    assert!(closed.elapsed() < Duration::from_millis(500), "{:?}", closed.elapsed());
    assert_eq!(s.closed.as_deref(), Some("`host` closed the link: its run stopped"));
    // Its answers still in flight do not bring the link back up.
    std::thread::sleep(Duration::from_millis(500));
    assert!(!ws.state().up);
}
