//! The top bar: the e-stop (always first, always visible), the mode, and
//! the recording controls. Every button has a single-key shortcut so an
//! operator with both hands on the leader arms can drive a session.

use eframe::egui::{self, Color32, Key, RichText};
use foresight_runtime::msg::{recorder_state, Mode};

use crate::model::Model;
use foresight_runtime::operator::Command;

/// Keys and what they do; also shown in the window's help line.
pub const SHORTCUTS: &[(Key, Command, &str)] = &[
    (Key::Space, Command::EStop, "Space"),
    (Key::T, Command::Teleop, "T"),
    (Key::P, Command::Policy, "P"),
    (Key::H, Command::Hold, "H"),
    (Key::ArrowRight, Command::Next, "Right"),
    (Key::ArrowLeft, Command::Rerecord, "Left"),
    (Key::Escape, Command::StopRecording, "Esc"),
    (Key::Delete, Command::Discard, "Del"),
];

pub fn shortcut_of(cmd: &Command) -> &'static str {
    SHORTCUTS.iter().find(|(_, c, _)| c == cmd).map_or("", |(_, _, k)| k)
}

/// Commands whose keys were pressed this frame.
pub fn pressed(ctx: &egui::Context) -> Vec<Command> {
    ctx.input(|i| SHORTCUTS.iter().filter(|(k, _, _)| i.key_pressed(*k)).map(|(_, c, _)| c.clone()).collect())
}

fn mode_color(mode: Mode) -> Color32 {
    match mode {
        Mode::Teleop => Color32::from_rgb(80, 200, 120),
        Mode::Policy => Color32::from_rgb(120, 160, 255),
        Mode::Hold => Color32::from_rgb(230, 190, 60),
        Mode::EStop => Color32::from_rgb(240, 60, 60),
    }
}

/// Draws the bar; returns the commands its buttons gave.
pub fn show(ui: &mut egui::Ui, model: &Model) -> Vec<Command> {
    let mut out = Vec::new();
    // Wrapped, so a narrow window moves the recording controls to a second
    // row instead of cutting them off; the e-stop is first either way.
    ui.horizontal_wrapped(|ui| {
        let estop = egui::Button::new(RichText::new("E-STOP").strong().size(20.0).color(Color32::WHITE))
            .fill(Color32::from_rgb(200, 30, 30))
            .min_size(egui::vec2(110.0, 36.0));
        if ui.add(estop).on_hover_text("Emergency stop (Space): latched until teleop, policy or hold").clicked() {
            out.push(Command::EStop);
        }
        ui.separator();
        match &model.mode {
            Some((mode, reason)) => {
                ui.label(RichText::new(mode.as_str().to_uppercase()).strong().size(18.0).color(mode_color(*mode)));
                ui.label(RichText::new(reason).weak());
            }
            None => {
                ui.label(RichText::new("no mode yet").weak());
            }
        }
        ui.separator();
        for (cmd, label) in [(Command::Teleop, "Teleop"), (Command::Policy, "Policy"), (Command::Hold, "Hold")] {
            let enabled = cmd != Command::Policy || model.policy.is_some();
            let b = ui.add_enabled(enabled, egui::Button::new(format!("{label} [{}]", shortcut_of(&cmd))));
            if b.clicked() {
                out.push(cmd);
            }
        }
        if let Some(status) = &model.recorder {
            ui.separator();
            recording(ui, status.as_ref(), &mut out);
        }
    });
    out
}

fn recording(ui: &mut egui::Ui, status: Option<&foresight_runtime::msg::RecorderStatus>, out: &mut Vec<Command>) {
    let text = match status {
        None => "recorder starting...".to_string(),
        Some(s) => match s.state {
            recorder_state::RECORDING => format!(
                "REC episode {} · {} frames · {:.1} s left · {} saved",
                s.episode, s.frames, s.remaining_s, s.saved
            ),
            recorder_state::RESETTING => format!("reset: next episode in {:.1} s · {} saved", s.remaining_s, s.saved),
            recorder_state::DONE => format!("recording done · {} saved", s.saved),
            recorder_state::FAILED => format!("recording FAILED · {} saved intact", s.saved),
            _ => "recorder idle".to_string(),
        },
    };
    let color = match status.map(|s| s.state) {
        Some(recorder_state::RECORDING) => Color32::from_rgb(240, 80, 80),
        Some(recorder_state::FAILED) => Color32::from_rgb(240, 60, 60),
        _ => ui.visuals().text_color(),
    };
    ui.label(RichText::new(text).color(color).monospace());
    let active = status.is_some_and(|s| matches!(s.state, recorder_state::RECORDING | recorder_state::RESETTING));
    for (cmd, label) in [
        (Command::Next, "Next"),
        (Command::Rerecord, "Re-record"),
        (Command::Discard, "Discard"),
        (Command::StopRecording, "Stop recording"),
    ] {
        if ui.add_enabled(active, egui::Button::new(format!("{label} [{}]", shortcut_of(&cmd)))).clicked() {
            out.push(cmd);
        }
    }
}
