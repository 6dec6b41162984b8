//! The top bar: the e-stop (always first, always visible), the mode, and
//! the recording controls. Every button has a single-key shortcut so an
//! operator with both hands on the leader arms can drive a session.

use eframe::egui::{self, Color32, Key, RichText};
use foresight_core::msg::{recorder_state, Mode};

use crate::model::Model;
use crate::UiCommand;

/// Keys and what they do; also shown in the window's help line.
pub const SHORTCUTS: &[(Key, UiCommand, &str)] = &[
    (Key::Space, UiCommand::EStop, "Space"),
    (Key::T, UiCommand::Teleop, "T"),
    (Key::P, UiCommand::Policy, "P"),
    (Key::H, UiCommand::Hold, "H"),
    (Key::ArrowRight, UiCommand::Next, "Right"),
    (Key::ArrowLeft, UiCommand::Rerecord, "Left"),
    (Key::Escape, UiCommand::StopRecording, "Esc"),
    (Key::Delete, UiCommand::Discard, "Del"),
];

pub fn shortcut_of(cmd: UiCommand) -> &'static str {
    SHORTCUTS.iter().find(|(_, c, _)| *c == cmd).map_or("", |(_, _, k)| k)
}

/// Commands whose keys were pressed this frame.
pub fn pressed(ctx: &egui::Context) -> Vec<UiCommand> {
    ctx.input(|i| SHORTCUTS.iter().filter(|(k, _, _)| i.key_pressed(*k)).map(|(_, c, _)| *c).collect())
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
pub fn show(ui: &mut egui::Ui, model: &Model) -> Vec<UiCommand> {
    let mut out = Vec::new();
    // Wrapped, so a narrow window moves the recording controls to a second
    // row instead of cutting them off; the e-stop is first either way.
    ui.horizontal_wrapped(|ui| {
        let estop = egui::Button::new(RichText::new("E-STOP").strong().size(20.0).color(Color32::WHITE))
            .fill(Color32::from_rgb(200, 30, 30))
            .min_size(egui::vec2(110.0, 36.0));
        if ui.add(estop).on_hover_text("Emergency stop (Space): latched until teleop, policy or hold").clicked() {
            out.push(UiCommand::EStop);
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
        for (cmd, label) in [(UiCommand::Teleop, "Teleop"), (UiCommand::Policy, "Policy"), (UiCommand::Hold, "Hold")] {
            let enabled = cmd != UiCommand::Policy || model.policy.is_some();
            let b = ui.add_enabled(enabled, egui::Button::new(format!("{label} [{}]", shortcut_of(cmd))));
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

fn recording(ui: &mut egui::Ui, status: Option<&foresight_core::msg::RecorderStatus>, out: &mut Vec<UiCommand>) {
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
        (UiCommand::Next, "Next"),
        (UiCommand::Rerecord, "Re-record"),
        (UiCommand::Discard, "Discard"),
        (UiCommand::StopRecording, "Stop recording"),
    ] {
        if ui.add_enabled(active, egui::Button::new(format!("{label} [{}]", shortcut_of(cmd)))).clicked() {
            out.push(cmd);
        }
    }
}
