//! One module per part of the window; each draws from the [`crate::Model`].

pub mod arms;
pub mod cameras;
pub mod controls;
pub mod imagination;
pub mod scene;
pub mod status;

use std::collections::HashMap;

use eframe::egui::{self, ColorImage, TextureHandle, TextureOptions};

/// GPU textures by name, each re-uploaded only when its content changes.
#[derive(Default)]
pub struct Textures {
    map: HashMap<String, (u64, TextureHandle)>,
}

impl Textures {
    /// Uploads `image` as texture `key` (replacing what was there).
    pub fn upload(&mut self, ctx: &egui::Context, key: &str, version: u64, image: ColorImage) {
        match self.map.get_mut(key) {
            Some((v, handle)) => {
                handle.set(image, TextureOptions::LINEAR);
                *v = version;
            }
            None => {
                let handle = ctx.load_texture(key, image, TextureOptions::LINEAR);
                self.map.insert(key.to_string(), (version, handle));
            }
        }
    }

    pub fn version(&self, key: &str) -> Option<u64> {
        self.map.get(key).map(|(v, _)| *v)
    }

    pub fn get(&self, key: &str) -> Option<&TextureHandle> {
        self.map.get(key).map(|(_, h)| h)
    }
}

/// A greyed-out line saying what is missing, instead of fake data.
pub fn missing(ui: &mut egui::Ui, text: &str) {
    ui.label(egui::RichText::new(text).italics().weak());
}

/// The largest size of aspect `w:h` that fits `avail`.
pub fn fit(w: usize, h: usize, avail: egui::Vec2) -> egui::Vec2 {
    if w == 0 || h == 0 {
        return egui::Vec2::ZERO;
    }
    let scale = (avail.x / w as f32).min(avail.y / h as f32).max(0.05);
    egui::vec2(w as f32 * scale, h as f32 * scale)
}
