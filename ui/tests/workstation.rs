//! The window driven the way an operator drives it: controls found by their
//! accessible labels, keys pressed, and the commands that reach the run
//! checked. Snapshots of the main screen, rendered with wgpu (llvmpipe on
//! CI), are kept in `tests/snapshots` (`UPDATE_SNAPSHOTS=1` rewrites them).

use std::sync::mpsc::{self, Receiver};

use eframe::egui;
use egui_kittest::kittest::{NodeT, Queryable};
use egui_kittest::Harness;
use foresight_runtime::kinematics::{default_base, PlacedArm, RobotModel};
use foresight_runtime::msg::{recorder_state, Header, Mode, RecorderStatus};
use foresight_ui::model::{ArmView, CameraView, ChunkView, Compared, ImaginedFrames, NodeStatus, PolicyView};
use foresight_ui::panels::scene::SceneResources;
use foresight_ui::{Command, Model, Workstation};

fn harness(model: Model) -> (Harness<'static, Workstation>, Receiver<Command>) {
    let (tx, rx) = mpsc::channel();
    let app = Workstation::new(model, tx);
    // The renderer eframe would give the window, with the 3-D view's pipeline.
    let render_state = egui_kittest::wgpu::create_render_state(
        egui_kittest::wgpu::default_wgpu_setup(),
        eframe::egui_wgpu::RendererOptions::PREDICTABLE,
    );
    SceneResources::register(&render_state);
    let h = Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .renderer(egui_kittest::wgpu::WgpuTestRenderer::from_render_state(render_state))
        .build_ui_state(|ui, app: &mut Workstation| app.show(ui), app);
    (h, rx)
}

fn sent(rx: &Receiver<Command>) -> Vec<Command> {
    rx.try_iter().collect()
}

/// A frame with a gradient and a bright square whose position encodes `n`.
fn test_frame(w: usize, h: usize, n: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) * 3;
            rgb[i] = (x * 255 / w) as u8;
            rgb[i + 1] = (y * 255 / h) as u8;
            rgb[i + 2] = 60;
        }
    }
    let (sx, sy) = ((n * 13) % (w - 8), (n * 7) % (h - 8));
    for y in sy..sy + 8 {
        for x in sx..sx + 8 {
            let i = (y * w + x) * 3;
            rgb[i..i + 3].copy_from_slice(&[255, 255, 255]);
        }
    }
    rgb
}

fn recorder(state: u32) -> RecorderStatus {
    RecorderStatus {
        header: Header::default(),
        state,
        episode: 2,
        frames: 120,
        saved: 2,
        remaining_s: 3.5,
        last_save_s: 0.4,
    }
}

/// A run in policy mode with one camera, one arm pair, a chunk and its imagination.
fn busy_model() -> Model {
    let mut cam = CameraView::new("top");
    cam.set_frame(160, 120, &test_frame(160, 120, 3), 4.9);
    let vx300s = std::sync::Arc::new(RobotModel::shipped("vx300s").unwrap());
    let mut arms = Vec::new();
    for (i, name) in ["left", "right"].iter().enumerate() {
        let mut arm = ArmView {
            name: name.to_string(),
            kinematics: Some(PlacedArm { robot: vx300s.clone(), base: default_base(i, 2) }),
            leader_name: Some(format!("leader-{name}")),
            lower: foresight_runtime::robots::vx300s::LOWER.to_vec(),
            upper: foresight_runtime::robots::vx300s::UPPER.to_vec(),
            ..Default::default()
        };
        for k in 0..250 {
            let t = k as f64 * 0.02;
            let s = (t as f32 + i as f32).sin();
            let q = [s * 0.4, -0.3 + 0.2 * s, 0.4, 0.0, 0.5 + 0.2 * s, 0.0, 0.5];
            arm.follower.push(t, &q, 0);
            let mut l = q;
            l[0] += 0.05;
            arm.leader.push(t, &l, 0);
        }
        arms.push(arm);
    }
    // 14 dims: both arms' 7 joints, sweeping the waist and lifting the wrist.
    let actions = (0..50)
        .map(|k| {
            let s = k as f32 / 49.0;
            let arm = |sign: f32| [sign * 0.6 * s, -0.3 + 0.3 * s, 0.4, 0.0, 0.5 - 0.4 * s, 0.0, 1.0 - s];
            arm(1.0).into_iter().chain(arm(-1.0)).collect()
        })
        .collect();
    let chunk = ChunkView { observation_s: 4.6, period_s: 0.02, actions, latency_ms: 212.0, executing: true };
    let imagined = ImaginedFrames {
        observation_s: 4.6,
        frame_period_s: 0.08,
        width: 64,
        height: 48,
        frames: (0..3).map(|i| test_frame(64, 48, i)).collect(),
        version: 1,
    };
    Model {
        setup: "test".into(),
        now_s: 5.0,
        mode: Some((Mode::Policy, "run started".into())),
        cameras: vec![cam],
        arms,
        policy: Some(PolicyView {
            chunk: Some(chunk),
            chunks: 7,
            compared: Some(Compared {
                imagined: ImaginedFrames { observation_s: 4.2, version: 1, ..imagined.clone() },
                real: ImaginedFrames {
                    observation_s: 4.2,
                    frames: (0..3).map(|i| test_frame(64, 48, i + 1)).collect(),
                    version: 1,
                    ..imagined.clone()
                },
                imagined_db: vec![24.5, 21.25, f64::NAN],
                floor_db: vec![19.0, 16.5, 15.0],
            }),
            imagined: Some(imagined),
            has_tokenizer: true,
            arms: ["left", "right"]
                .iter()
                .map(|a| (a.to_string(), foresight_runtime::robots::vx300s::JOINT_NAMES.map(String::from).to_vec()))
                .collect(),
        }),
        recorder: Some(Some(recorder(recorder_state::RECORDING))),
        nodes: vec![
            NodeStatus {
                name: "sim".into(),
                kind: "sim".into(),
                running: true,
                restarts: 0,
                exit: None,
                last_lines: vec![],
            },
            NodeStatus {
                name: "policy".into(),
                kind: "policy".into(),
                running: false,
                restarts: 1,
                exit: Some("killed by SIGKILL".into()),
                last_lines: vec!["[policy] loaded checkpoint".into(), "[policy] chunk 7 in 212 ms".into()],
            },
        ],
        ..Default::default()
    }
}

#[test]
fn the_estop_button_sends_estop_within_one_frame() {
    let (mut h, rx) = harness(busy_model());
    h.run();
    assert!(sent(&rx).is_empty(), "nothing is sent before anyone acts");
    h.get_by_label("E-STOP").click();
    h.step();
    assert_eq!(sent(&rx), vec![Command::EStop]);
}

#[test]
fn the_estop_is_there_on_an_empty_run_too() {
    let (mut h, rx) = harness(Model::default());
    h.run();
    h.get_by_label("E-STOP").click();
    h.step();
    assert_eq!(sent(&rx), vec![Command::EStop]);
}

#[test]
fn single_keys_drive_modes_and_recording() {
    let (mut h, rx) = harness(busy_model());
    h.run();
    for (key, cmd) in [
        (egui::Key::Space, Command::EStop),
        (egui::Key::T, Command::Teleop),
        (egui::Key::P, Command::Policy),
        (egui::Key::H, Command::Hold),
        (egui::Key::ArrowRight, Command::Next),
        (egui::Key::ArrowLeft, Command::Rerecord),
        (egui::Key::Escape, Command::StopRecording),
        (egui::Key::Delete, Command::Discard),
    ] {
        h.key_press(key);
        h.step();
        assert_eq!(sent(&rx), vec![cmd], "key {key:?}");
    }
}

#[test]
fn mode_and_recording_buttons_send_their_commands() {
    let (mut h, rx) = harness(busy_model());
    h.run();
    for (label, cmd) in [
        ("Teleop [T]", Command::Teleop),
        ("Policy [P]", Command::Policy),
        ("Hold [H]", Command::Hold),
        ("Next [Right]", Command::Next),
        ("Re-record [Left]", Command::Rerecord),
        ("Discard [Del]", Command::Discard),
        ("Stop recording [Esc]", Command::StopRecording),
    ] {
        h.get_by_label(label).click();
        h.step();
        assert_eq!(sent(&rx), vec![cmd], "button {label}");
    }
}

#[test]
fn recording_buttons_are_off_when_the_recording_is_done() {
    let mut model = busy_model();
    model.recorder = Some(Some(recorder(recorder_state::DONE)));
    let (mut h, rx) = harness(model);
    h.run();
    h.get_by_label("recording done · 2 saved");
    h.get_by_label("Next [Right]").click();
    h.step();
    assert!(sent(&rx).is_empty());
}

#[test]
fn the_recorder_status_is_shown() {
    let (mut h, _rx) = harness(busy_model());
    h.run();
    h.get_by_label("REC episode 2 · 120 frames · 3.5 s left · 2 saved");
    h.state_mut().model.recorder = Some(Some(recorder(recorder_state::RESETTING)));
    h.run();
    h.get_by_label("reset: next episode in 3.5 s · 2 saved");
}

#[test]
fn a_dead_node_shows_as_dead_with_its_last_lines() {
    let (mut h, _rx) = harness(busy_model());
    h.run();
    h.get_by_label("DEAD");
    h.get_by_label("killed by SIGKILL");
    h.get_by_label("[policy] chunk 7 in 212 ms");
}

#[test]
fn panels_say_what_is_missing() {
    let (mut h, _rx) = harness(Model { cameras: vec![CameraView::new("wrist")], ..Default::default() });
    h.run();
    h.get_by_label("waiting for camera `wrist`...");
    h.get_by_label("no policy in this setup: start one with `foresight run --policy DIR`");
    h.get_by_label("this setup has no follower arms");
    assert!(h.query_by_label("Policy [P]").is_some_and(|n| n.accesskit_node().is_disabled()));

    let mut model = busy_model();
    model.policy.as_mut().unwrap().imagined = None;
    model.policy.as_mut().unwrap().has_tokenizer = false;
    let (mut h, _rx) = harness(model);
    h.run();
    h.get_by_label("no tokenizer: imagined frames need one (`--tokenizer DIR`)");
}

#[test]
fn hovering_an_imagined_frame_moves_the_shared_cursor() {
    let (mut h, _rx) = harness(busy_model());
    h.run();
    assert_eq!(h.state().cursor(), None);
    h.get_by_label("imagined frame 2").hover();
    h.run();
    let t = h.state().cursor().expect("hovering a frame sets the cursor");
    assert!((t - 0.24).abs() < 1e-9, "cursor {t}");
    h.get_by_label("imagined frame 1").hover();
    h.run();
    assert!((h.state().cursor().unwrap() - 0.16).abs() < 1e-9);
}

#[test]
fn the_imagination_view_shows_an_imagination_above_what_then_happened() {
    let (mut h, _rx) = harness(busy_model());
    h.run();
    for i in 0..3 {
        h.get_by_label(&format!("compared/imagined frame {i}"));
        h.get_by_label(&format!("compared/real frame {i}"));
    }
    h.get_by_label("+0.08 s: 24.5 dB (19.0)");
    h.get_by_label("+0.24 s: … dB (15.0)");
    // The compared frames grow into the room under the strip (they are what
    // shows whether the cube was imagined), up to the strip's size, and stay
    // on screen: this 800-px window needs no scrolling to see them.
    let strip = h.get_by_label("imagined frame 0").rect().height();
    for row in ["compared/imagined", "compared/real"] {
        let r = h.get_by_label(&format!("{row} frame 0")).rect();
        assert!(r.height() > 100.0 && r.height() <= strip + 0.5, "{row}: {} px high, the strip {strip}", r.height());
        assert!(r.bottom() < 800.0, "{row} ends at {} px, below the window", r.bottom());
    }

    let mut model = busy_model();
    model.policy.as_mut().unwrap().compared = None;
    let (mut h, _rx) = harness(model);
    h.run();
    h.get_by_label("waiting for an imagined future to happen...");
}

#[test]
fn a_new_camera_frame_reaches_the_screen() {
    let (mut h, _rx) = harness(busy_model());
    h.run();
    h.get_by_label("top · frame 1");
    h.state_mut().model.cameras[0].set_frame(160, 120, &test_frame(160, 120, 4), 5.0);
    h.run();
    h.get_by_label("top · frame 2");
    assert!(h.state().model.cameras[0].pending.is_none(), "the frame went to its texture");
}

/// The window's own fps line changes from run to run, and so does its
/// width: hide the whole row to the window's edge.
fn hide_frame_timer(h: &mut Harness<'static, Workstation>) {
    let r = h.get_by_label_contains("window:").rect();
    h.mask(egui::Rect::from_min_max(r.min, egui::pos2(1280.0, r.max.y)));
}

#[test]
fn main_screen_snapshot() {
    let (mut h, _rx) = harness(busy_model());
    h.run();
    hide_frame_timer(&mut h);
    h.snapshot("main_screen");
}

#[test]
fn empty_run_snapshot() {
    let (mut h, _rx) = harness(Model { setup: "empty".into(), ..Default::default() });
    h.run();
    hide_frame_timer(&mut h);
    h.snapshot("empty_run");
}
