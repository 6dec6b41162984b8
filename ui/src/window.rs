//! Opening the native window: eframe with the wgpu renderer (Vulkan; Mesa's
//! llvmpipe on machines without a GPU).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};

use anyhow::Context;
use eframe::egui;
use foresight_runtime::setup::Setup;

use crate::{feed::Feed, Command, RunView, Workstation};

pub struct WindowOptions {
    pub setup: Setup,
    pub start_ns: u64,
    pub run: Arc<dyn RunView>,
    pub commands: Sender<Command>,
    /// Save the window as rendered at the end of the run.
    pub screenshot: Option<PathBuf>,
}

/// What the window measured, for the run report.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WindowSummary {
    pub frames: usize,
    /// Time between frames, ms, from the window's own frame timer.
    pub frame_ms_p50: f64,
    pub frame_ms_p99: f64,
    /// Frames each camera panel received (and uploaded to its texture).
    pub camera_frames: BTreeMap<String, u64>,
    pub screenshot: Option<String>,
    /// Seconds from the run's start to the first frame showing imagined frames.
    pub first_imagined_s: Option<f64>,
}

/// What the app leaves behind when eframe ends it (see `Workstation::on_exit`).
#[derive(Default)]
pub(crate) struct Leftover {
    pub frame_ms: Vec<f64>,
    pub camera_frames: BTreeMap<String, u64>,
    pub first_imagined_s: Option<f64>,
}

/// Runs the window until it is closed or the run ends (any thread).
pub fn run_window(opts: WindowOptions) -> anyhow::Result<WindowSummary> {
    let (feed, model) = Feed::open(&opts.setup, opts.start_ns).context("the window cannot open the bus")?;
    let out = Arc::new(Mutex::new(Leftover::default()));
    let app = Workstation::new(model, opts.commands)
        .with_feed(feed, opts.run)
        .with_screenshot(opts.screenshot.clone())
        .with_leftover(out.clone());
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title(format!("Foresight — {}", opts.setup.name()))
            .with_inner_size([1440.0, 900.0]),
        renderer: eframe::Renderer::Wgpu,
        wgpu_options: eframe::egui_wgpu::WgpuConfiguration {
            surface: eframe::egui_wgpu::SurfaceConfig {
                present_mode: present_mode(),
                desired_maximum_frame_latency: Some(2),
            },
            ..Default::default()
        },
        // The launcher's main thread supervises the nodes (their parent-death
        // signal is tied to it), so the window runs on a thread of its own.
        event_loop_builder: Some(Box::new(|b| {
            use winit::platform::x11::EventLoopBuilderExtX11;
            b.with_any_thread(true);
        })),
        ..Default::default()
    };
    eframe::run_native(
        "foresight",
        native,
        Box::new(move |cc| {
            if let Some(render_state) = cc.wgpu_render_state.as_ref() {
                crate::panels::scene::SceneResources::register(render_state);
            }
            Ok(Box::new(app))
        }),
    )
    .map_err(|e| anyhow::anyhow!("cannot open the window: {e} (use --headless to run without one)"))?;
    let Leftover { frame_ms: mut ms, camera_frames, first_imagined_s } =
        std::mem::take(&mut *out.lock().expect("leftover"));
    let frames = ms.len();
    ms.sort_by(f64::total_cmp);
    let screenshot = opts.screenshot.filter(|p| p.exists()).map(|p| p.display().to_string());
    Ok(WindowSummary {
        frames,
        frame_ms_p50: foresight_runtime::stats::percentile(&ms, 0.5),
        frame_ms_p99: foresight_runtime::stats::percentile(&ms, 0.99),
        camera_frames,
        screenshot,
        first_imagined_s,
    })
}

/// `FORESIGHT_PRESENT=immediate|mailbox|fifo` overrides the default (vsync).
fn present_mode() -> eframe::wgpu::PresentMode {
    use eframe::wgpu::PresentMode;
    match std::env::var("FORESIGHT_PRESENT").as_deref() {
        Ok("immediate") => PresentMode::Immediate,
        Ok("mailbox") => PresentMode::Mailbox,
        Ok("fifo") => PresentMode::Fifo,
        Ok("novsync") => PresentMode::AutoNoVsync,
        _ => PresentMode::AutoVsync,
    }
}

pub fn save_png(path: &Path, image: &egui::ColorImage) -> anyhow::Result<()> {
    let [w, h] = image.size;
    // Opaque, as it was on screen.
    let rgba: Vec<u8> = image.pixels.iter().flat_map(|p| [p.r(), p.g(), p.b(), 255]).collect();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    image::save_buffer(path, &rgba, w as u32, h as u32, image::ExtendedColorType::Rgba8)
        .with_context(|| format!("cannot write the screenshot {}", path.display()))
}
