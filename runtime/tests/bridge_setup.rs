//! `[[bridge]]`, `[policy] remote` and `world = FILE`: split setups load,
//! mistakes say which bridge and what to change.

use std::path::Path;

use foresight_runtime::setup::{BridgeSpec, FrameCodec, NodeKind, Setup};

fn setups() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/setups")
}

const WS: &str = r#"
name = "ws"
[sim]
name = "sim"
task = "transfer-cube"
arms = ["left", "right"]
camera = { name = "top", width = 64, height = 48 }

[[leader]]
name = "operator"
driver = "scripted"
arms = ["leader-left", "leader-right"]

[policy]
remote = "link"

[[bridge]]
name = "link"
connect = ["tcp/127.0.0.1:7447"]
export = ["camera/*/frame", "arm/*/state", "control/mode"]
import = ["arm/*/command", "policy/chunk"]
"#;

fn parse(text: &str) -> Result<Setup, String> {
    Setup::parse(text, Path::new("setups/x.toml")).map_err(|e| e.to_string())
}

#[test]
fn the_split_setups_load_and_the_host_runs_only_the_policy_and_its_bridge() {
    let host = Setup::load(&setups().join("policy-host.toml")).unwrap();
    assert!(host.serves_remote_world());
    assert_eq!(host.world_name(), "sim-transfer-cube-remote-policy");
    let kinds: Vec<_> = host.nodes().iter().map(|n| (n.name.clone(), n.kind)).collect();
    assert_eq!(kinds, [("policy".to_string(), NodeKind::Policy), ("to-workstation".to_string(), NodeKind::Bridge)]);
    // The policy still sees the world's followers and camera.
    let followers: Vec<String> = host.followers().into_iter().map(|f| f.name).collect();
    assert_eq!(followers, ["left", "right"]);
    assert_eq!(host.cameras()[0].name, "top");
    assert_eq!(host.control_hz, 50.0);

    let ws = Setup::load(&setups().join("sim-transfer-cube-remote-policy.toml")).unwrap();
    assert!(ws.policy_checkpoint().is_none(), "the policy runs on the other host");
    assert!(!ws.nodes().iter().any(|n| n.kind == NodeKind::Policy));
    let b = &ws.bridge[0];
    assert_eq!(b.prefix(&ws), host.bridge[0].prefix(&host), "both sides meet under one key prefix");
    assert_eq!(b.frames, FrameCodec::Jpeg);
    // `arm/*/command` is the followers' only; `arm/*/state` the leaders' too.
    let imports = BridgeSpec::topics(&ws, &b.import);
    assert!(imports.contains(&"arm/left/command".to_string()));
    assert!(!imports.iter().any(|t| t.contains("leader-left/command")), "{imports:?}");
    assert!(BridgeSpec::topics(&ws, &b.export).contains(&"arm/leader-left/state".to_string()));
}

#[test]
fn a_bridge_without_endpoints_or_with_an_echo_is_refused() {
    let e = parse(&WS.replace("connect = [\"tcp/127.0.0.1:7447\"]\n", "")).unwrap_err();
    assert!(e.contains("bridge `link` needs `listen` or `connect` endpoints"), "{e}");
    let e = parse(&WS.replace("\"control/mode\"]", "\"control/mode\", \"policy/chunk\"]")).unwrap_err();
    assert!(e.contains("both exports and imports `policy/chunk`"), "{e}");
    let e = parse(&WS.replace("\"policy/chunk\"]", "\"policy/chunks\"]")).unwrap_err();
    assert!(e.starts_with("setups/x.toml:"), "{e}");
    assert!(e.contains("cannot carry `policy/chunks`"), "{e}");
    let e = parse(&WS.replace("tcp/127.0.0.1:7447", "udp/127.0.0.1:7447")).unwrap_err();
    assert!(e.contains("must be tcp/HOST:PORT or tls/HOST:PORT"), "{e}");
    let e = parse(&WS.replace("tcp/127.0.0.1:7447", "tls/gpu:7447")).unwrap_err();
    assert!(e.contains("is TLS but the bridge has no [bridge.tls]"), "{e}");
}

#[test]
fn a_remote_policy_needs_a_bridge_that_brings_its_chunks() {
    let e = parse(&WS.replace("remote = \"link\"", "remote = \"lnk\"")).unwrap_err();
    assert!(e.contains("policy.remote names bridge `lnk`, but no [[bridge]] has that name"), "{e}");
    let e = parse(&WS.replace("import = [\"arm/*/command\", \"policy/chunk\"]", "import = [\"arm/*/command\"]"))
        .unwrap_err();
    assert!(e.contains("does not import `policy/chunk`"), "{e}");
    let e = parse(&WS.replace("remote = \"link\"", "start = true")).unwrap_err();
    assert!(e.contains("[policy] needs `checkpoint`"), "{e}");
}

#[test]
fn a_host_setup_takes_its_world_and_nothing_else() {
    let dir = std::env::temp_dir().join(format!("foresight-world-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("ws.toml"), WS).unwrap();
    let host = |extra: &str| {
        format!("name = \"gpu\"\nworld = \"ws.toml\"\n{extra}\n[policy]\ncheckpoint = \"p\"\n[[bridge]]\nname = \"up\"\nlisten = [\"tcp/0.0.0.0:7447\"]\nexport = [\"policy/chunk\"]\n")
    };
    let path = dir.join("gpu.toml");
    let s = Setup::parse(&host(""), &path).unwrap();
    assert_eq!(s.world_name(), "ws");
    assert_eq!(s.bridge[0].prefix(&s), "foresight/ws");
    let e = Setup::parse(&host("[[camera]]\nname = \"c\"\ndriver = \"test-pattern\""), &path).unwrap_err().to_string();
    assert!(e.contains("takes its arms, leaders, cameras and sim from there"), "{e}");
    let e = Setup::parse(&host("").replace("ws.toml", "nowhere.toml"), &path).unwrap_err().to_string();
    assert!(e.contains("world:") && e.contains("nowhere.toml"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_access_key_comes_from_its_file_and_an_empty_one_is_an_error() {
    let dir = std::env::temp_dir().join(format!("foresight-key-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = WS.replace("[[bridge]]\nname = \"link\"", "[[bridge]]\nname = \"link\"\naccess_key_file = \"key.txt\"");
    let s = Setup::parse(&text, &dir.join("ws.toml")).unwrap();
    std::fs::write(dir.join("key.txt"), "s3cret\n").unwrap();
    assert_eq!(s.bridge[0].access_key(&s).unwrap().as_deref(), Some("s3cret"));
    std::fs::write(dir.join("key.txt"), "\n").unwrap();
    assert!(s.bridge[0].access_key(&s).unwrap_err().to_string().contains("the access key file is empty"));
    std::fs::remove_file(dir.join("key.txt")).unwrap();
    let e = s.bridge[0].access_key(&s).unwrap_err().to_string();
    assert!(e.contains("key.txt") && e.contains("cannot read the access key"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
