//! Setup parsing: good files load, bad ones say which file, line and field.

use std::path::Path;

use foresight_runtime::setup::{NodeKind, Restart, Setup};

const GOOD: &str = r#"
name = "bench"
control_hz = 50

[[camera]]
name = "top"
driver = "test-pattern"
width = 320
height = 240

[[arm]]
name = "left"
driver = "standin"
lower = [-1.0, -1.0]
upper = [1.0, 1.0]
restart = "never"

[[leader]]
name = "lead"
driver = "waves"
lower = [-1.0, -1.0]
upper = [1.0, 1.0]

[[teleop]]
leader = "lead"
follower = "left"

[rrd]
cameras = ["top"]
"#;

fn parse(text: &str) -> Result<Setup, String> {
    Setup::parse(text, Path::new("setups/x.toml")).map_err(|e| e.to_string())
}

#[test]
fn a_good_setup_loads_with_defaults() {
    let s = parse(GOOD).unwrap();
    assert_eq!(s.name(), "bench");
    let nodes = s.nodes();
    let kinds: Vec<_> = nodes.iter().map(|n| (n.name.as_str(), n.kind)).collect();
    assert_eq!(kinds, [("top", NodeKind::Camera), ("left", NodeKind::Arm), ("lead", NodeKind::Leader)]);
    assert_eq!(nodes[1].restart, Restart::Never);
    assert_eq!(nodes[0].restart, Restart::OnFailure);
    assert_eq!(nodes[0].max_restarts, 3);
    assert_eq!(s.camera("top").unwrap().fps, 30.0);
    assert_eq!(s.checks.stall_ms, 500);
}

#[test]
fn the_shipped_setups_load() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/setups");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            Setup::load(&path).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 1, "no setups in {}", dir.display());
}

#[test]
fn a_mistyped_field_names_file_line_and_field() {
    let bad = GOOD.replace("control_hz = 50", "control_hz = 50\ncontrl = 3");
    let e = parse(&bad).unwrap_err();
    assert!(e.starts_with("setups/x.toml:4:"), "{e}");
    assert!(e.contains("unknown field `contrl`"), "{e}");
}

#[test]
fn a_missing_field_is_named() {
    let bad = GOOD.replace("driver = \"standin\"\n", "");
    let e = parse(&bad).unwrap_err();
    assert!(e.contains("missing field `driver`"), "{e}");
    assert!(e.starts_with("setups/x.toml:"), "{e}");
}

#[test]
fn an_unknown_node_kind_is_rejected_with_the_known_ones() {
    let bad = format!("{GOOD}\n[[lidar]]\nname = \"l\"\n");
    let e = parse(&bad).unwrap_err();
    assert!(e.contains("unknown field `lidar`"), "{e}");
    assert!(e.contains("camera"), "lists the kinds: {e}");
}

#[test]
fn an_unknown_driver_lists_the_known_ones() {
    let bad = GOOD.replace("driver = \"test-pattern\"", "driver = \"usb\"");
    let e = parse(&bad).unwrap_err();
    assert!(e.contains("unknown variant `usb`") && e.contains("test-pattern"), "{e}");
    assert!(e.starts_with("setups/x.toml:7:"), "{e}");
}

#[test]
fn a_missing_camera_is_named_with_its_line() {
    let bad = GOOD.replace("cameras = [\"top\"]", "cameras = [\"front\"]");
    let e = parse(&bad).unwrap_err();
    assert!(e.contains("camera `front`") && e.contains("defined: top"), "{e}");
    let line = GOOD.lines().position(|l| l.starts_with("cameras")).unwrap() + 1;
    assert!(e.starts_with(&format!("setups/x.toml:{line}:")), "{e}");
}

#[test]
fn teleop_must_name_existing_arms_with_matching_joints() {
    let e = parse(&GOOD.replace("follower = \"left\"", "follower = \"lefty\"")).unwrap_err();
    assert!(e.contains("no [[arm]] has that name") && e.contains("defined: left"), "{e}");
    let e = parse(&GOOD.replacen(
        "lower = [-1.0, -1.0]\nupper = [1.0, 1.0]\n\n[[teleop]]",
        "lower = [-1.0]\nupper = [1.0]\n\n[[teleop]]",
        1,
    ))
    .unwrap_err();
    assert!(e.contains("the leader has 1 joints, the follower 2"), "{e}");
}

#[test]
fn limits_and_names_are_checked() {
    let e = parse(&GOOD.replacen("upper = [1.0, 1.0]", "upper = [1.0, -2.0]", 1)).unwrap_err();
    assert!(e.contains("joint 1 has lower -1 ≥ upper -2"), "{e}");
    let e = parse(&GOOD.replace("name = \"bench\"", "name = \"Bench Rig\"")).unwrap_err();
    assert!(e.contains("name `Bench Rig`") && e.starts_with("setups/x.toml:2:"), "{e}");
    let e = parse(&GOOD.replace("name = \"lead\"", "name = \"left\"")).unwrap_err();
    assert!(e.contains("`left` is used twice"), "{e}");
}

#[test]
fn a_missing_file_says_which() {
    let e = Setup::load(Path::new("/nonexistent/setup.toml")).unwrap_err().to_string();
    assert!(e.starts_with("/nonexistent/setup.toml: cannot read"), "{e}");
}

const SIM: &str = r#"
name = "simrig"

[sim]
name = "sim"
task = "insertion"
arms = ["left", "right"]
camera = { name = "top", width = 320, height = 240 }

[[leader]]
name = "operator"
driver = "scripted"
arms = ["leader-left", "leader-right"]

[[teleop]]
leader = "leader-left"
follower = "left"
"#;

#[test]
fn a_sim_setup_lists_its_followers_leaders_and_camera() {
    let s = parse(SIM).unwrap();
    let followers: Vec<_> = s.followers().into_iter().map(|f| (f.name, f.node, f.lower.len())).collect();
    assert_eq!(followers, [("left".into(), "sim".into(), 7), ("right".into(), "sim".into(), 7)]);
    let leaders: Vec<_> = s.leader_arms().into_iter().map(|l| (l.name, l.node)).collect();
    assert_eq!(leaders, [("leader-left".into(), "operator".into()), ("leader-right".into(), "operator".into())]);
    let cams = s.cameras();
    assert_eq!((cams[0].name.as_str(), cams[0].node.as_str(), cams[0].width), ("top", "sim", 320));
    let kinds: Vec<_> = s.nodes().into_iter().map(|n| n.kind).collect();
    assert_eq!(kinds, [NodeKind::Sim, NodeKind::Leader]);
}

#[test]
fn a_scripted_operator_needs_a_sim_and_two_arms() {
    let no_sim = SIM.replace("[sim]\nname = \"sim\"\ntask = \"insertion\"\narms = [\"left\", \"right\"]\ncamera = { name = \"top\", width = 320, height = 240 }\n", "");
    let e = parse(&no_sim).unwrap_err();
    assert!(e.contains("has no [sim]"), "{e}");
    let e = parse(&SIM.replace("arms = [\"leader-left\", \"leader-right\"]", "arms = [\"leader-left\"]")).unwrap_err();
    assert!(e.contains("needs `arms = [LEFT, RIGHT]`"), "{e}");
    let e = parse(&SIM.replace("task = \"insertion\"", "task = \"stacking\"")).unwrap_err();
    assert!(e.contains("unknown variant `stacking`") && e.contains("transfer-cube"), "{e}");
}

#[test]
fn piper_mit_gains_are_checked() {
    let piper = r#"
name = "p"

[[arm]]
name = "left"
driver = "piper"
can = { interface = "virtual", channel = "x", simulate = true }
MIT
"#;
    let with = |mit: &str| parse(&piper.replace("MIT", mit));
    let s = with("mit = { kp = [40, 40, 40, 20, 20, 20], kd = [1.0] }").unwrap();
    let (kp, kd) = s.arm[0].mit.as_ref().unwrap().gains().unwrap();
    assert_eq!((kp[3], kd[5]), (20.0, 1.0));
    let e = with("mit = { kp = [40, 40], kd = [1.0] }").unwrap_err();
    assert!(e.contains("take 6 values") && e.contains("got 2 and 1"), "{e}");
    let e = with("mit = { kp = [40, 40, 40, 20, 600, 20], kd = [1.0] }").unwrap_err();
    assert!(e.contains("joint 5") && e.contains("kp 600"), "{e}");
    assert!(e.starts_with("setups/x.toml:5:"), "points at the arm: {e}");
    let e = parse(&GOOD.replace("restart = \"never\"", "restart = \"never\"\nmit = { kp = [1.0], kd = [1.0] }"))
        .unwrap_err();
    assert!(e.contains("`mit` is for Piper followers"), "{e}");
}

#[test]
fn the_policy_precision_is_f32_or_bf16() {
    let with = |p: &str| parse(&format!("{SIM}\n[policy]\ncheckpoint = \"p\"\n{p}\n"));
    assert_eq!(with("precision = \"bf16\"").unwrap().policy.unwrap().precision.as_deref(), Some("bf16"));
    assert_eq!(with("").unwrap().policy.unwrap().precision, None);
    let e = with("precision = \"int4\"").unwrap_err();
    assert!(e.contains("policy.precision: `int4` is not one of f32, bf16"), "{e}");
}
