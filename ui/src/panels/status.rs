//! Per-stream rate, drops and latency; per-node state, restarts and, for a
//! dead node, its last log lines; the policy's and the window's own timing.

use eframe::egui::{self, Color32, RichText};

use crate::model::Model;
use crate::FrameTimer;

pub fn show(ui: &mut egui::Ui, model: &Model, frames: &FrameTimer) {
    let (p50, p99) = frames.percentiles_ms();
    // One line however long the figures get (a slow frame must not move the panel).
    let timing = format!("window: {:.0} fps · frame p50 {p50:.1} ms · p99 {p99:.1} ms", frames.fps());
    ui.add(egui::Label::new(timing).truncate());
    if let Some(c) = model.policy.as_ref().and_then(|p| p.chunk.as_ref()) {
        ui.label(format!("policy: observation to chunk {:.0} ms", c.latency_ms));
    }
    ui.separator();
    ui.label(RichText::new("nodes").strong());
    if model.nodes.is_empty() {
        ui.label(RichText::new("no node information").weak());
    }
    egui::Grid::new("nodes").striped(true).show(ui, |ui| {
        for n in &model.nodes {
            ui.label(format!("{} ({})", n.name, n.kind));
            if n.running {
                ui.label(RichText::new("running").color(Color32::from_rgb(80, 200, 120)));
            } else {
                ui.label(RichText::new("DEAD").strong().color(Color32::from_rgb(240, 60, 60)));
            }
            ui.label(format!("{} restarts", n.restarts));
            ui.label(RichText::new(n.exit.as_deref().unwrap_or("")).weak());
            ui.end_row();
        }
    });
    for n in model.nodes.iter().filter(|n| !n.running && !n.last_lines.is_empty()) {
        ui.label(RichText::new(format!("last lines of `{}`:", n.name)).strong());
        for line in &n.last_lines {
            ui.label(RichText::new(line).monospace().small());
        }
    }
    ui.separator();
    ui.label(RichText::new("streams").strong());
    egui::Grid::new("streams").striped(true).show(ui, |ui| {
        ui.label("service");
        ui.label("Hz");
        ui.label("drops");
        // Measured where the window reads (once per window frame), so it is
        // how old what is on screen is; the bus's own latency is in the report.
        ui.label("age p50").on_hover_text("publish → read by this window; the run's report has the bus latency");
        ui.end_row();
        for (name, s) in &model.streams {
            // Service names carry the setup prefix; the topic is what people know.
            let topic = name.splitn(3, '/').nth(2).unwrap_or(name);
            ui.label(RichText::new(topic).monospace());
            ui.label(format!("{:.1}", s.rate_hz));
            ui.label(format!("{}", s.drops));
            ui.label(format!("{:.0} µs", s.latency_p50_us));
            ui.end_row();
        }
    });
}
