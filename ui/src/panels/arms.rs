//! A panel per follower arm: every joint's position within its limits (the
//! leader's as a tick), and one joint's leader vs follower trace over time.

use std::collections::HashMap;

use eframe::egui::{self, Color32, Stroke};
use egui_plot::{HLine, Legend, Line, LineStyle, Plot, PlotPoints};
use foresight_runtime::msg::arm_flags;

use super::missing;
use crate::model::{ArmView, Model, HISTORY_S};

pub const FOLLOWER: Color32 = Color32::from_rgb(80, 170, 255);
pub const LEADER: Color32 = Color32::from_rgb(255, 170, 60);
const LIMIT: Color32 = Color32::from_rgb(220, 70, 70);

pub fn show(ui: &mut egui::Ui, model: &Model, selected: &mut HashMap<String, usize>) {
    if model.arms.is_empty() {
        missing(ui, "this setup has no follower arms");
        return;
    }
    for arm in &model.arms {
        let joint = selected.entry(arm.name.clone()).or_insert(0);
        egui::CollapsingHeader::new(egui::RichText::new(title(arm)).strong())
            .id_salt(("arm", &arm.name))
            .default_open(true)
            .show(ui, |ui| arm_panel(ui, arm, model.now_s, joint));
    }
}

fn title(arm: &ArmView) -> String {
    let mut t = arm.name.clone();
    if let Some(l) = &arm.leader_name {
        t += &format!("  <- {l}");
    }
    let f = arm.follower.flags;
    for (bit, word) in [
        (arm_flags::ESTOP, "E-STOPPED"),
        (arm_flags::FAULT, "FAULT"),
        (arm_flags::WATCHDOG, "watchdog hold"),
        (arm_flags::HOLD, "holding"),
        (arm_flags::CLAMPED, "clamped"),
    ] {
        if f & bit != 0 {
            t += &format!("  [{word}]");
        }
    }
    t
}

fn arm_panel(ui: &mut egui::Ui, arm: &ArmView, now_s: f64, joint: &mut usize) {
    let Some(q) = arm.follower.latest() else {
        missing(ui, &format!("no state from `{}` yet", arm.name));
        return;
    };
    let leader = arm.leader.latest();
    // Position of each joint within its limits; click one to plot it.
    for (j, &v) in q.iter().enumerate() {
        let (lo, hi) = (arm.lower.get(j).copied().unwrap_or(-1.0), arm.upper.get(j).copied().unwrap_or(1.0));
        let frac = |x: f32| if hi > lo { ((x - lo) / (hi - lo)).clamp(0.0, 1.0) } else { 0.5 };
        ui.horizontal(|ui| {
            let label = egui::RichText::new(format!("j{j} {v:+.3}")).monospace();
            if ui.selectable_label(*joint == j, label).clicked() {
                *joint = j;
            }
            let (rect, _) =
                ui.allocate_exact_size(egui::vec2(ui.available_width().max(40.0), 10.0), egui::Sense::hover());
            let p = ui.painter();
            p.rect_filled(rect, 2.0, ui.visuals().extreme_bg_color);
            let x = |f: f32| rect.left() + f * rect.width();
            let near_limit = frac(v) < 0.02 || frac(v) > 0.98;
            let fill = if near_limit { LIMIT } else { FOLLOWER };
            p.rect_filled(egui::Rect::from_min_max(rect.min, egui::pos2(x(frac(v)), rect.max.y)), 2.0, fill);
            if let Some(l) = leader.and_then(|l| l.get(j)) {
                let lx = x(frac(*l));
                p.line_segment(
                    [egui::pos2(lx, rect.top() - 2.0), egui::pos2(lx, rect.bottom() + 2.0)],
                    Stroke::new(2.0, LEADER),
                );
            }
        });
    }
    *joint = (*joint).min(q.len().saturating_sub(1));
    let j = *joint;
    Plot::new(("joint plot", &arm.name))
        .height(110.0)
        .legend(Legend::default())
        .include_x(now_s - HISTORY_S)
        .include_x(now_s)
        .show_background(false)
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .x_axis_label("s")
        .show(ui, |plot| {
            plot.line(Line::new(format!("follower j{j}"), PlotPoints::from(arm.follower.joint(j))).color(FOLLOWER));
            if arm.leader_name.is_some() {
                let pts = PlotPoints::from(arm.leader.joint(j));
                plot.line(Line::new(format!("leader j{j}"), pts).color(LEADER).style(LineStyle::dashed_dense()));
            }
            if let (Some(lo), Some(hi)) = (arm.lower.get(j), arm.upper.get(j)) {
                plot.hline(HLine::new("limits", *lo as f64).color(LIMIT));
                plot.hline(HLine::new("limits", *hi as f64).color(LIMIT));
            }
        });
}
