//! The 3-D view: both arms posed by forward kinematics from their measured
//! joints, and the latest action chunk's end-effector paths (the executed
//! part dimmed). Lines drawn by a small wgpu pipeline inside egui's render
//! pass (a paint callback); drag to orbit, scroll to zoom.

use eframe::egui::{self, Color32};
use eframe::egui_wgpu::{self, wgpu};
use nalgebra::{Isometry3, Matrix4, Perspective3, Point3, Vector3};

use super::missing;
use crate::model::Model;

/// One line vertex: position (m, world frame) and colour (linear RGBA).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    pub pos: [f32; 3],
    pub color: [f32; 4],
}

/// The orbit camera, kept between frames.
#[derive(Debug, Clone, Copy)]
pub struct Orbit {
    pub yaw: f32,
    pub pitch: f32,
    pub distance: f32,
    pub target: [f32; 3],
}

impl Default for Orbit {
    fn default() -> Self {
        Self { yaw: -0.6, pitch: 0.5, distance: 2.2, target: [0.0, 0.0, 0.25] }
    }
}

impl Orbit {
    pub fn eye(&self) -> Point3<f32> {
        let t = Point3::from(self.target);
        t + Vector3::new(
            self.distance * self.pitch.cos() * self.yaw.cos(),
            self.distance * self.pitch.cos() * self.yaw.sin(),
            self.distance * self.pitch.sin(),
        )
    }

    /// World → wgpu clip space (depth 0…1) for a view of this aspect.
    pub fn view_proj(&self, aspect: f32) -> Matrix4<f32> {
        let view = Isometry3::look_at_rh(&self.eye(), &Point3::from(self.target), &Vector3::z()).to_homogeneous();
        let proj = Perspective3::new(aspect.max(0.1), 0.8, 0.05, 50.0).to_homogeneous();
        // OpenGL's depth −1…1 → wgpu's 0…1.
        let mut gl_to_wgpu = Matrix4::identity();
        gl_to_wgpu[(2, 2)] = 0.5;
        gl_to_wgpu[(2, 3)] = 0.5;
        gl_to_wgpu * proj * view
    }
}

fn rgba(c: Color32, alpha: f32) -> [f32; 4] {
    let [r, g, b, _] = c.to_normalized_gamma_f32();
    [r, g, b, alpha]
}

fn line(out: &mut Vec<Vertex>, a: Point3<f64>, b: Point3<f64>, color: [f32; 4]) {
    out.push(Vertex { pos: [a.x as f32, a.y as f32, a.z as f32], color });
    out.push(Vertex { pos: [b.x as f32, b.y as f32, b.z as f32], color });
}

/// The line list of one frame: floor grid, arms, chunk paths.
pub fn scene_lines(model: &Model) -> Vec<Vertex> {
    let mut out = Vec::new();
    let grid = [0.35, 0.35, 0.35, 0.6];
    for i in -10..=10 {
        let v = i as f64 * 0.1;
        line(&mut out, Point3::new(v, -1.0, 0.0), Point3::new(v, 1.0, 0.0), grid);
        line(&mut out, Point3::new(-1.0, v, 0.0), Point3::new(1.0, v, 0.0), grid);
    }
    let arm_colour = rgba(super::arms::FOLLOWER, 1.0);
    for arm in &model.arms {
        let (Some(kin), Some(q)) = (&arm.kinematics, arm.follower.latest()) else { continue };
        let chain = kin.chain(q);
        for w in chain.windows(2) {
            line(&mut out, w[0], w[1], arm_colour);
        }
        // A small cross at the tool point.
        let tip = *chain.last().expect("chain has a tool point");
        for d in [Vector3::x(), Vector3::y(), Vector3::z()] {
            line(&mut out, tip - d * 0.015, tip + d * 0.015, rgba(Color32::WHITE, 1.0));
        }
    }
    if let Some(paths) = chunk_paths(model) {
        let executed =
            model.policy.as_ref().and_then(|p| p.chunk.as_ref()).map_or(0, |c| c.executed_steps(model.now_s));
        for path in paths {
            for (k, w) in path.windows(2).enumerate() {
                let colour =
                    if k < executed { rgba(Color32::GRAY, 0.5) } else { rgba(Color32::from_rgb(250, 220, 60), 1.0) };
                line(&mut out, w[0], w[1], colour);
            }
        }
    }
    out
}

/// The tool point of each follower at every step of the latest chunk. The
/// chunk's action vector is the followers' joints one arm after the other.
pub fn chunk_paths(model: &Model) -> Option<Vec<Vec<Point3<f64>>>> {
    let chunk = model.policy.as_ref()?.chunk.as_ref()?;
    let mut paths = Vec::new();
    let mut offset = 0;
    for arm in &model.arms {
        let joints = arm.lower.len();
        if let Some(kin) = &arm.kinematics {
            paths.push(kin.tool_path(&chunk.actions, offset, joints));
        }
        offset += joints;
    }
    Some(paths)
}

/// Draws the view into the rest of `ui`.
pub fn show(ui: &mut egui::Ui, model: &Model, orbit: &mut Orbit) {
    if !model.arms.iter().any(|a| a.kinematics.is_some()) {
        missing(ui, "no arm with a robot description (assets/robots/) to draw");
        return;
    }
    let size = egui::vec2(ui.available_width(), ui.available_height().max(160.0));
    let (rect, response) = ui.allocate_exact_size(size, egui::Sense::drag());
    if response.dragged() {
        let d = response.drag_delta();
        orbit.yaw -= d.x * 0.01;
        orbit.pitch = (orbit.pitch + d.y * 0.01).clamp(-1.4, 1.4);
    }
    if response.hovered() {
        let scroll = ui.input(|i| i.smooth_scroll_delta.y);
        orbit.distance = (orbit.distance * (1.0 - scroll * 0.002)).clamp(0.3, 10.0);
    }
    let view_proj = orbit.view_proj(rect.width() / rect.height().max(1.0));
    let lines = scene_lines(model);
    ui.painter().add(egui_wgpu::Callback::new_paint_callback(rect, SceneCallback { view_proj, lines }));
    ui.painter().text(
        rect.left_top() + egui::vec2(6.0, 4.0),
        egui::Align2::LEFT_TOP,
        "3-D · drag to orbit · scroll to zoom",
        egui::FontId::proportional(11.0),
        ui.visuals().weak_text_color(),
    );
}

struct SceneCallback {
    view_proj: Matrix4<f32>,
    lines: Vec<Vertex>,
}

/// GPU objects of the view, made once per renderer.
pub struct SceneResources {
    pipeline: wgpu::RenderPipeline,
    uniforms: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    vertices: wgpu::Buffer,
    capacity: usize,
    count: u32,
}

const SHADER: &str = r#"
struct Uniforms { view_proj: mat4x4<f32> };
@group(0) @binding(0) var<uniform> u: Uniforms;

struct VsOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) color: vec4<f32>,
};

@vertex
fn vs_main(@location(0) pos: vec3<f32>, @location(1) color: vec4<f32>) -> VsOut {
    var out: VsOut;
    out.pos = u.view_proj * vec4<f32>(pos, 1.0);
    out.color = color;
    return out;
}

@fragment
fn fs_main(in: VsOut) -> @location(0) vec4<f32> {
    return in.color;
}
"#;

impl SceneResources {
    /// Makes the pipeline for `render_state`'s target and keeps it with the
    /// renderer, where the paint callback finds it.
    pub fn register(render_state: &egui_wgpu::RenderState) {
        let resources = SceneResources::new(&render_state.device, render_state.target_format);
        render_state.renderer.write().callback_resources.insert(resources);
    }

    fn new(device: &wgpu::Device, format: wgpu::TextureFormat) -> SceneResources {
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("scene lines"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("scene uniforms"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("scene"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("scene lines"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<Vertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x4],
                })],
                compilation_options: Default::default(),
            },
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                targets: &[Some(wgpu::ColorTargetState {
                    format,
                    blend: Some(wgpu::BlendState::ALPHA_BLENDING),
                    write_mask: wgpu::ColorWrites::ALL,
                })],
                compilation_options: Default::default(),
            }),
            primitive: wgpu::PrimitiveState { topology: wgpu::PrimitiveTopology::LineList, ..Default::default() },
            depth_stencil: None,
            multisample: wgpu::MultisampleState::default(),
            multiview_mask: None,
            cache: None,
        });
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("scene uniforms"),
            size: 64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("scene uniforms"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: uniforms.as_entire_binding() }],
        });
        let capacity = 4096;
        let vertices = SceneResources::vertex_buffer(device, capacity);
        SceneResources { pipeline, uniforms, bind_group, vertices, capacity, count: 0 }
    }

    fn vertex_buffer(device: &wgpu::Device, capacity: usize) -> wgpu::Buffer {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("scene vertices"),
            size: (capacity * std::mem::size_of::<Vertex>()) as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }
}

impl egui_wgpu::CallbackTrait for SceneCallback {
    fn prepare(
        &self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        _screen: &egui_wgpu::ScreenDescriptor,
        _encoder: &mut wgpu::CommandEncoder,
        resources: &mut egui_wgpu::CallbackResources,
    ) -> Vec<wgpu::CommandBuffer> {
        // Without registered resources (a renderer that did not set the
        // view up) there is nothing to draw with; the panel stays empty.
        let Some(r) = resources.get_mut::<SceneResources>() else { return Vec::new() };
        if self.lines.len() > r.capacity {
            r.capacity = self.lines.len().next_power_of_two();
            r.vertices = SceneResources::vertex_buffer(device, r.capacity);
        }
        queue.write_buffer(&r.uniforms, 0, bytemuck::cast_slice(self.view_proj.as_slice()));
        queue.write_buffer(&r.vertices, 0, bytemuck::cast_slice(&self.lines));
        r.count = self.lines.len() as u32;
        Vec::new()
    }

    fn paint(
        &self,
        _info: egui::PaintCallbackInfo,
        pass: &mut wgpu::RenderPass<'static>,
        resources: &egui_wgpu::CallbackResources,
    ) {
        let Some(r) = resources.get::<SceneResources>() else { return };
        pass.set_pipeline(&r.pipeline);
        pass.set_bind_group(0, &r.bind_group, &[]);
        pass.set_vertex_buffer(0, r.vertices.slice(..));
        pass.draw(0..r.count, 0..1);
    }
}
