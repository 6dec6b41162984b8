//! Foresight's workstation window (eframe/egui on wgpu): live cameras, a
//! panel per arm, the policy's imagination (action chunk beside the decoded
//! imagined frames), node and stream status, and the operator's controls.
//!
//! The window is a view and a source of operator commands: it reads the bus
//! through its own subscribers ([`feed::Feed`]) and sends operator [`Command`]s to
//! the console, which owns the mode and the safety checks. So the window can
//! do nothing a headless control script cannot.

pub mod feed;
pub mod model;
pub mod panels;
mod window;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Instant;

use eframe::egui;

pub use foresight_runtime::operator::Command;
pub use model::{Model, NodeStatus, RunView};
pub use window::{run_window, WindowOptions, WindowSummary};

/// The window's own frame timer: time between frames, over the last frames.
#[derive(Debug, Default)]
pub struct FrameTimer {
    last: Option<Instant>,
    recent_ms: VecDeque<f64>,
    /// Every frame interval of the run, for the report.
    pub all_ms: Vec<f64>,
}

impl FrameTimer {
    const RECENT: usize = 120;

    pub fn tick(&mut self) {
        let now = Instant::now();
        if let Some(last) = self.last {
            let ms = (now - last).as_secs_f64() * 1e3;
            self.recent_ms.push_back(ms);
            if self.recent_ms.len() > Self::RECENT {
                self.recent_ms.pop_front();
            }
            self.all_ms.push(ms);
        }
        self.last = Some(now);
    }

    pub fn percentiles_ms(&self) -> (f64, f64) {
        let mut v: Vec<f64> = self.recent_ms.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        (foresight_runtime::stats::percentile(&v, 0.5), foresight_runtime::stats::percentile(&v, 0.99))
    }

    pub fn fps(&self) -> f64 {
        let n = self.recent_ms.len();
        let total: f64 = self.recent_ms.iter().sum();
        if n == 0 || total <= 0.0 {
            0.0
        } else {
            n as f64 * 1e3 / total
        }
    }
}

/// The window's state between frames.
pub struct Workstation {
    pub model: Model,
    feed: Option<feed::Feed>,
    run: Option<Arc<dyn RunView>>,
    commands: Sender<Command>,
    textures: panels::Textures,
    /// Shared time cursor of the imagination panel (s after the observation).
    cursor: Option<f64>,
    selected_joint: HashMap<String, usize>,
    orbit: panels::scene::Orbit,
    pub frames: FrameTimer,
    /// The last command given, shown in the bottom bar.
    last_command: Option<Command>,
    feed_error: Option<String>,
    screenshot: Option<PathBuf>,
    /// Set once the screenshot is on disk (or failed), from eframe's callback.
    screenshot_done: Arc<std::sync::atomic::AtomicBool>,
    screenshot_asked: bool,
    /// When the window first saw the run ending.
    stopping_since: Option<Instant>,
    /// Where the frame timer goes when eframe ends the app.
    leftover: Option<Arc<std::sync::Mutex<window::Leftover>>>,
    /// Seconds into the run of the first frame drawn with imagined frames.
    first_imagined_s: Option<f64>,
}

impl Workstation {
    pub fn new(model: Model, commands: Sender<Command>) -> Self {
        Self {
            model,
            feed: None,
            run: None,
            commands,
            textures: panels::Textures::default(),
            cursor: None,
            selected_joint: HashMap::new(),
            orbit: panels::scene::Orbit::default(),
            frames: FrameTimer::default(),
            last_command: None,
            feed_error: None,
            screenshot: None,
            screenshot_done: Arc::new(std::sync::atomic::AtomicBool::new(false)),
            screenshot_asked: false,
            stopping_since: None,
            leftover: None,
            first_imagined_s: None,
        }
    }

    pub fn with_feed(mut self, feed: feed::Feed, run: Arc<dyn RunView>) -> Self {
        self.feed = Some(feed);
        self.run = Some(run);
        self
    }

    /// Save the window as rendered to this PNG when the run ends.
    pub fn with_screenshot(mut self, path: Option<PathBuf>) -> Self {
        self.screenshot = path;
        self
    }

    pub(crate) fn with_leftover(mut self, out: Arc<std::sync::Mutex<window::Leftover>>) -> Self {
        self.leftover = Some(out);
        self
    }

    /// The imagination panel's time cursor (s after the chunk's observation).
    pub fn cursor(&self) -> Option<f64> {
        self.cursor
    }

    fn send(&mut self, cmd: Command) {
        self.last_command = Some(cmd.clone());
        if self.commands.send(cmd).is_err() {
            self.feed_error = Some("the console is gone: commands cannot reach the run".into());
        }
    }

    /// Reads what arrived on the bus since the last frame.
    pub fn poll(&mut self) {
        if let Some(feed) = &mut self.feed {
            if let Err(e) = feed.poll(&mut self.model) {
                self.feed_error = Some(format!("{e:#}"));
            }
        }
        if let Some(run) = &self.run {
            self.model.nodes = run.nodes();
        }
    }

    /// Draws one frame of the whole window into `ui`.
    pub fn show(&mut self, ui: &mut egui::Ui) {
        self.frames.tick();
        // On a CPU rasteriser every filled pixel costs: the clear colour is
        // the panels' background, so they need not paint it again.
        ui.style_mut().visuals.panel_fill = egui::Color32::TRANSPARENT;
        // Keys first: the e-stop must not depend on anything drawn below.
        for cmd in panels::controls::pressed(ui.ctx()) {
            self.send(cmd);
        }
        let commands = egui::Panel::top("controls").show(ui, |ui| panels::controls::show(ui, &self.model)).inner;
        for cmd in commands {
            self.send(cmd);
        }
        egui::Panel::bottom("help").show(ui, |ui| {
            ui.horizontal(|ui| {
                let keys: Vec<String> = panels::controls::SHORTCUTS
                    .iter()
                    .map(|(_, c, k)| format!("{k} {}", format!("{c:?}").to_lowercase()))
                    .collect();
                ui.label(egui::RichText::new(keys.join(" · ")).small().weak());
                if let Some(c) = &self.last_command {
                    ui.label(egui::RichText::new(format!("sent: {c:?}")).small());
                }
                if let Some(e) = &self.feed_error {
                    ui.label(egui::RichText::new(e).small().color(egui::Color32::from_rgb(240, 60, 60)));
                }
            });
        });
        // With a policy, the imagination is what the window is for: it takes
        // the centre; the cameras, the 3-D view and the (collapsed) arms share
        // the left column.
        let policy = self.model.policy.is_some();
        egui::Panel::right("status").default_size(if policy { 230.0 } else { 300.0 }).show(ui, |ui| {
            egui::ScrollArea::vertical().id_salt("status scroll").show(ui, |ui| {
                ui.heading("Status");
                panels::status::show(ui, &self.model, &self.frames);
            });
        });
        egui::Panel::left("arms").default_size(if policy { 240.0 } else { 340.0 }).show(ui, |ui| {
            egui::ScrollArea::vertical().id_salt("arms scroll").show(ui, |ui| {
                if policy {
                    ui.heading("Cameras");
                    ui.allocate_ui(egui::vec2(ui.available_width(), 200.0), |ui| {
                        panels::cameras::show(ui, &mut self.model, &mut self.textures);
                    });
                    ui.separator();
                    ui.allocate_ui(egui::vec2(ui.available_width(), 220.0), |ui| {
                        panels::scene::show(ui, &self.model, &mut self.orbit);
                    });
                    ui.separator();
                }
                egui::CollapsingHeader::new(egui::RichText::new("Arms").heading()).default_open(!policy).show(
                    ui,
                    |ui| {
                        panels::arms::show(ui, &self.model, &mut self.selected_joint);
                    },
                );
            });
        });
        if policy {
            egui::CentralPanel::default().show(ui, |ui| {
                egui::ScrollArea::vertical().id_salt("imagination scroll").show(ui, |ui| {
                    ui.heading("Imagination");
                    panels::imagination::show(ui, &self.model, &mut self.textures, &mut self.cursor);
                });
            });
            return;
        }
        egui::Panel::bottom("imagination").default_size(120.0).resizable(true).show(ui, |ui| {
            ui.heading("Imagination");
            panels::imagination::show(ui, &self.model, &mut self.textures, &mut self.cursor);
        });
        egui::CentralPanel::default().show(ui, |ui| {
            let cameras_h = ui.available_height() * 0.55;
            ui.allocate_ui(egui::vec2(ui.available_width(), cameras_h), |ui| {
                ui.heading("Cameras");
                panels::cameras::show(ui, &mut self.model, &mut self.textures);
            });
            ui.separator();
            panels::scene::show(ui, &self.model, &mut self.orbit);
        });
    }

    /// True once the window may close: the run ended and the screenshot
    /// (if one was asked for) is saved.
    fn handle_end(&mut self, ctx: &egui::Context) -> bool {
        let stopping = self.run.as_ref().is_some_and(|r| r.stopping());
        if !stopping {
            return false;
        }
        let since = *self.stopping_since.get_or_insert_with(Instant::now);
        let Some(path) = self.screenshot.clone() else { return true };
        // A hidden window renders nothing, so its screenshot never comes:
        // the run must still end.
        if since.elapsed() > std::time::Duration::from_secs(3) {
            tracing::warn!("the screenshot did not arrive within 3 s; closing without it");
            return true;
        }
        if !self.screenshot_asked {
            self.screenshot_asked = true;
            let done = self.screenshot_done.clone();
            ctx.request_screenshot(move |image| {
                if let Err(e) = window::save_png(&path, &image) {
                    tracing::error!("screenshot: {e:#}");
                }
                done.store(true, std::sync::atomic::Ordering::SeqCst);
            });
        }
        self.screenshot_done.load(std::sync::atomic::Ordering::SeqCst)
    }
}

/// What the window clears to; panels are left unfilled on top of it.
pub const BACKGROUND: egui::Color32 = egui::Color32::from_rgb(27, 27, 27);

impl eframe::App for Workstation {
    fn clear_color(&self, _visuals: &egui::Visuals) -> [f32; 4] {
        // egui-wgpu renders to a non-sRGB target: colours are gamma-encoded.
        BACKGROUND.to_normalized_gamma_f32()
    }

    fn logic(&mut self, ctx: &egui::Context, _frame: &mut eframe::Frame) {
        self.poll();
        if self.first_imagined_s.is_none() && self.model.policy.as_ref().is_some_and(|p| p.imagined.is_some()) {
            self.first_imagined_s = Some(self.model.now_s);
        }
        if self.handle_end(ctx) {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
        ctx.request_repaint();
    }

    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }

    fn on_exit(&mut self) {
        if let Some(out) = &self.leftover {
            *out.lock().expect("leftover") = window::Leftover {
                frame_ms: std::mem::take(&mut self.frames.all_ms),
                camera_frames: self.model.cameras.iter().map(|c| (c.name.clone(), c.frames)).collect(),
                first_imagined_s: self.first_imagined_s,
            };
        }
    }
}
