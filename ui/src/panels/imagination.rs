//! The imagination panel: the latest action chunk as per-dimension
//! trajectories over its horizon, the part already executed shaded, and
//! beside it the decoded imagined future frames. One time cursor links the
//! two: hover a time in the plot and its frame lights up, hover a frame and
//! the plot marks its time.

use eframe::egui::{self, Color32, Stroke};
use egui_plot::{Legend, Line, Plot, PlotPoints, Span, VLine};

use super::{fit, missing, Textures};
use crate::model::{ChunkView, ImaginedFrames, Model};

const CURSOR: Color32 = Color32::from_rgb(250, 220, 60);
const EXECUTED: Color32 = Color32::from_rgba_premultiplied(90, 90, 90, 60);

/// `cursor`: seconds after the chunk's observation, shared by plot and strip.
pub fn show(ui: &mut egui::Ui, model: &Model, textures: &mut Textures, cursor: &mut Option<f64>) {
    let Some(policy) = &model.policy else {
        missing(ui, "no policy in this setup: start one with `foresight run --policy DIR`");
        return;
    };
    let Some(chunk) = &policy.chunk else {
        missing(ui, "waiting for the policy's first action chunk...");
        return;
    };
    ui.label(format!(
        "chunk {} · {} steps x {} dims · {:.0} ms from observation to chunk",
        policy.chunks,
        chunk.actions.len(),
        chunk.actions.first().map_or(0, Vec::len),
        chunk.latency_ms
    ));
    let strip_w = (ui.available_width() * 0.45).max(120.0);
    let mut hovered_plot = None;
    ui.horizontal_top(|ui| {
        let plot_w = ui.available_width() - strip_w - ui.spacing().item_spacing.x;
        ui.vertical(|ui| {
            ui.set_width(plot_w);
            hovered_plot = chunk_plot(ui, chunk, model.now_s, *cursor);
        });
        ui.vertical(|ui| {
            ui.set_width(strip_w);
            match &policy.imagined {
                Some(frames) => {
                    if let Some(t) = frame_strip(ui, frames, textures, *cursor) {
                        *cursor = Some(t);
                    }
                }
                None if policy.has_tokenizer => missing(ui, "waiting for the first imagined frames..."),
                None => missing(ui, "no tokenizer: imagined frames need one (`--tokenizer DIR`)"),
            }
        });
    });
    if let Some(t) = hovered_plot {
        *cursor = Some(t);
    }
}

/// Draws the chunk; returns the hovered time, if any.
fn chunk_plot(ui: &mut egui::Ui, chunk: &ChunkView, now_s: f64, cursor: Option<f64>) -> Option<f64> {
    let executed = chunk.executed_steps(now_s) as f64 * chunk.period_s;
    let dims = chunk.actions.first().map_or(0, Vec::len);
    let mut plot = Plot::new("action chunk").height(ui.available_height().clamp(120.0, 260.0));
    // Two arms' worth of dimensions would hide the plot behind its legend.
    if dims <= 8 {
        plot = plot.legend(Legend::default());
    }
    let response = plot
        .include_x(0.0)
        .include_x(chunk.horizon_s())
        .show_background(false)
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .x_axis_label("s after the observation")
        .show(ui, |plot| {
            if executed > 0.0 {
                plot.span(Span::new("executed", 0.0..=executed).fill(EXECUTED));
            }
            for j in 0..dims {
                let pts: Vec<[f64; 2]> =
                    chunk.actions.iter().enumerate().map(|(k, a)| [k as f64 * chunk.period_s, a[j] as f64]).collect();
                plot.line(Line::new(format!("a{j}"), PlotPoints::from(pts)));
            }
            if let Some(t) = cursor {
                plot.vline(VLine::new("cursor", t).color(CURSOR).width(2.0));
            }
            plot.pointer_coordinate().map(|p| p.x)
        });
    if response.response.hovered() {
        response.inner.map(|t| t.clamp(0.0, chunk.horizon_s()))
    } else {
        None
    }
}

/// Draws the imagined frames; returns the time of the hovered frame, if any.
fn frame_strip(
    ui: &mut egui::Ui,
    frames: &ImaginedFrames,
    textures: &mut Textures,
    cursor: Option<f64>,
) -> Option<f64> {
    let n = frames.frames.len();
    if n == 0 {
        missing(ui, "the policy sent an empty imagination");
        return None;
    }
    for (i, rgb) in frames.frames.iter().enumerate() {
        let key = format!("imagined/{i}");
        if textures.version(&key) != Some(frames.version) && rgb.len() == frames.width * frames.height * 3 {
            let image = egui::ColorImage::from_rgb([frames.width, frames.height], rgb);
            textures.upload(ui.ctx(), &key, frames.version, image);
        }
    }
    ui.label("imagined future frames");
    let highlighted = cursor.and_then(|t| frames.frame_at(t));
    let spacing = ui.spacing().item_spacing.x;
    let cell = egui::vec2((ui.available_width() - spacing * (n as f32 - 1.0)) / n as f32, 200.0);
    let size = fit(frames.width, frames.height, cell);
    let mut hovered = None;
    ui.horizontal(|ui| {
        for i in 0..n {
            let Some(tex) = textures.get(&format!("imagined/{i}")) else { continue };
            ui.vertical(|ui| {
                let r = ui.add(
                    egui::Image::new((tex.id(), size))
                        .alt_text(format!("imagined frame {i}"))
                        .sense(egui::Sense::hover()),
                );
                if highlighted == Some(i) {
                    ui.painter().rect_stroke(
                        r.rect.expand(1.0),
                        2.0,
                        Stroke::new(3.0, CURSOR),
                        egui::StrokeKind::Outside,
                    );
                }
                if r.hovered() {
                    hovered = Some(frames.frame_time(i));
                }
                ui.label(egui::RichText::new(format!("+{:.2} s", frames.frame_time(i))).small());
            });
        }
    });
    hovered
}
