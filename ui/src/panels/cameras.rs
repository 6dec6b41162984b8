//! Live camera views, side by side.

use eframe::egui;

use super::{fit, missing, Textures};
use crate::model::Model;

pub fn show(ui: &mut egui::Ui, model: &mut Model, textures: &mut Textures) {
    if model.cameras.is_empty() {
        missing(ui, "this setup has no cameras");
        return;
    }
    let n = model.cameras.len();
    let avail = ui.available_size();
    let spacing = ui.spacing().item_spacing.x;
    let cell = egui::vec2((avail.x - spacing * (n as f32 - 1.0)) / n as f32, avail.y - 20.0);
    ui.horizontal_top(|ui| {
        for cam in &mut model.cameras {
            let key = format!("camera/{}", cam.name);
            if let Some(image) = cam.pending.take() {
                textures.upload(ui.ctx(), &key, cam.frames, image);
            }
            ui.vertical(|ui| {
                ui.set_width(cell.x);
                ui.label(egui::RichText::new(format!("{} · frame {}", cam.name, cam.frames)).monospace());
                match textures.get(&key) {
                    Some(tex) => {
                        let size = fit(cam.width, cam.height, cell);
                        ui.add(egui::Image::new((tex.id(), size)).alt_text(format!("camera {}", cam.name)));
                    }
                    None => missing(ui, &format!("waiting for camera `{}`...", cam.name)),
                }
            });
        }
    });
}
