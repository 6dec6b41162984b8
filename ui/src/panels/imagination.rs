//! The imagination panel: the latest action chunk as per-joint trajectories
//! over its horizon, one plot per arm, the part already executed shaded;
//! under them the decoded imagined future frames; under those the newest
//! imagination whose future has happened, above the real frames, with
//! their scores. One time cursor links plots and frames: hover a time in a
//! plot and its frame lights up, hover a frame and the plots mark its time.

use eframe::egui::{self, Color32, Stroke};
use egui_plot::{Legend, Line, Plot, PlotPoints, Span, VLine};

use super::{fit, missing, Textures};
use crate::model::{ChunkView, Compared, ImaginedFrames, Model};

const CURSOR: Color32 = Color32::from_rgb(250, 220, 60);
const EXECUTED: Color32 = Color32::from_rgba_premultiplied(90, 90, 90, 60);
/// The tallest an imagined frame is drawn, px.
const STRIP_HEIGHT: f32 = 140.0;
/// The smallest a compared frame is drawn, px.
const COMPARED_MIN_HEIGHT: f32 = 95.0;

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
        "chunk {} · {} steps x {} dims · {:.0} ms from observation to chunk · {}",
        policy.chunks,
        chunk.actions.len(),
        chunk.actions.first().map_or(0, Vec::len),
        chunk.latency_ms,
        if chunk.executing { "executing" } else { "imagined only (teleop: P hands the arms to the policy)" }
    ));
    // The trajectories over the full width, one plot per arm; the imagined
    // frames under them, as large as the width allows.
    let hovered_plot = arm_plots(ui, chunk, &policy.arms, model.now_s, *cursor);
    match &policy.imagined {
        Some(frames) => {
            if let Some(t) = frame_strip(ui, frames, textures, *cursor) {
                *cursor = Some(t);
            }
        }
        None if policy.has_tokenizer => missing(ui, "waiting for the first imagined frames..."),
        None => missing(ui, "no tokenizer: imagined frames need one (`--tokenizer DIR`)"),
    }
    if let Some(t) = hovered_plot {
        *cursor = Some(t);
    }
    ui.separator();
    match &policy.compared {
        Some(c) => compared_rows(ui, c, textures),
        None if policy.has_tokenizer => missing(ui, "waiting for an imagined future to happen..."),
        None => {}
    }
}

/// An imagination above what then happened, with each frame's PSNR
/// against reality and that of holding the observed frame still.
fn compared_rows(ui: &mut egui::Ui, c: &Compared, textures: &mut Textures) {
    ui.label(format!(
        "imagined at {:.1} s (top) against what then happened (bottom): PSNR, and in brackets the observed frame held still",
        c.real.observation_s
    ));
    let n = c.real.frames.len().min(c.imagined.frames.len());
    if n == 0 {
        return;
    }
    upload_frames(ui, textures, "compared/imagined", &c.imagined, n);
    upload_frames(ui, textures, "compared/real", &c.real, n);
    // Both rows as large as the strip above where the visible height allows
    // it (the cube is a few pixels of the frame), never below a readable size.
    let gap = ui.spacing().item_spacing.y;
    let label = ui.text_style_height(&egui::TextStyle::Small) + 2.0 * gap;
    let room = (ui.clip_rect().bottom() - ui.cursor().top() - label) / 2.0 - gap;
    let size = fit(c.real.width, c.real.height, cell(ui, n, room.clamp(COMPARED_MIN_HEIGHT, STRIP_HEIGHT)));
    ui.horizontal(|ui| {
        for i in 0..n {
            ui.vertical(|ui| {
                for row in ["compared/imagined", "compared/real"] {
                    if let Some(tex) = textures.get(&format!("{row}/{i}")) {
                        ui.add(egui::Image::new((tex.id(), size)).alt_text(format!("{row} frame {i}")));
                    }
                }
                let db = |v: Option<&f64>| v.filter(|v| v.is_finite()).map_or("…".to_string(), |v| format!("{v:.1}"));
                ui.label(
                    egui::RichText::new(format!(
                        "+{:.2} s: {} dB ({})",
                        c.real.frame_time(i),
                        db(c.imagined_db.get(i)),
                        db(c.floor_db.get(i))
                    ))
                    .small(),
                );
            });
        }
    });
}

/// One plot per arm, side by side (14 lines in one plot read as none);
/// returns the hovered time, if any.
fn arm_plots(
    ui: &mut egui::Ui,
    chunk: &ChunkView,
    arms: &[(String, Vec<String>)],
    now_s: f64,
    cursor: Option<f64>,
) -> Option<f64> {
    let dims = chunk.actions.first().map_or(0, Vec::len);
    let fits = arms.iter().map(|(_, j)| j.len()).sum::<usize>() == dims && !arms.is_empty();
    let groups: Vec<(String, Vec<String>)> = match fits {
        true => arms.to_vec(),
        false => vec![("actions".into(), (0..dims).map(|j| format!("a{j}")).collect())],
    };
    let mut hovered = None;
    let width =
        (ui.available_width() - ui.spacing().item_spacing.x * (groups.len() as f32 - 1.0)) / groups.len() as f32;
    ui.horizontal_top(|ui| {
        let mut offset = 0;
        for (name, joints) in &groups {
            ui.vertical(|ui| {
                ui.set_width(width);
                ui.label(egui::RichText::new(name).strong());
                let columns = offset..offset + joints.len();
                if let Some(t) = chunk_plot(ui, chunk, name, joints, columns, now_s, cursor) {
                    hovered = Some(t);
                }
            });
            offset += joints.len();
        }
    });
    hovered
}

/// Draws one arm's part of the chunk; returns the hovered time, if any.
fn chunk_plot(
    ui: &mut egui::Ui,
    chunk: &ChunkView,
    name: &str,
    joints: &[String],
    columns: std::ops::Range<usize>,
    now_s: f64,
    cursor: Option<f64>,
) -> Option<f64> {
    let executed = chunk.executed_steps(now_s) as f64 * chunk.period_s;
    let mut plot = Plot::new(format!("action chunk {name}")).height(170.0);
    // The legend sits in room of its own right of the chunk's end, so that it
    // never hides the end of the trajectories.
    let mut right = chunk.horizon_s();
    if joints.len() <= 8 {
        plot = plot.legend(Legend::default().position(egui_plot::Corner::RightTop));
        right *= 1.45;
    }
    let response = plot
        .include_x(0.0)
        .include_x(right)
        .show_background(false)
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .x_axis_label("s after the observation")
        .show(ui, |plot| {
            if executed > 0.0 {
                plot.span(Span::new("executed", 0.0..=executed).fill(EXECUTED));
            }
            for (label, j) in joints.iter().zip(columns.clone()) {
                let pts: Vec<[f64; 2]> = chunk
                    .actions
                    .iter()
                    .enumerate()
                    .filter_map(|(k, a)| a.get(j).map(|v| [k as f64 * chunk.period_s, *v as f64]))
                    .collect();
                plot.line(Line::new(label.clone(), PlotPoints::from(pts)));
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
    upload_frames(ui, textures, "imagined", frames, n);
    ui.label("imagined future frames");
    let highlighted = cursor.and_then(|t| frames.frame_at(t));
    let size = fit(frames.width, frames.height, cell(ui, n, STRIP_HEIGHT));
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

/// Uploads the first `n` of `frames` as textures `{prefix}/{i}`, each only
/// when its content changed (and only if it has the size it says).
fn upload_frames(ui: &egui::Ui, textures: &mut Textures, prefix: &str, frames: &ImaginedFrames, n: usize) {
    for (i, rgb) in frames.frames.iter().enumerate().take(n) {
        let key = format!("{prefix}/{i}");
        if textures.version(&key) != Some(frames.version) && rgb.len() == frames.width * frames.height * 3 {
            let image = egui::ColorImage::from_rgb([frames.width, frames.height], rgb);
            textures.upload(ui.ctx(), &key, frames.version, image);
        }
    }
}

/// One of `n` cells side by side across the width, `height` high.
fn cell(ui: &egui::Ui, n: usize, height: f32) -> egui::Vec2 {
    let spacing = ui.spacing().item_spacing.x;
    egui::vec2((ui.available_width() - spacing * (n as f32 - 1.0)) / n as f32, height)
}
