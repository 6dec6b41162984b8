//! The run's rerun recording: camera images, leader and follower joints and
//! supervisor events, all on one `time` timeline (seconds since run start).

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context;

pub struct RrdLog {
    rec: rerun::RecordingStream,
    start_ns: u64,
    image_period_ns: u64,
    last_image_ns: HashMap<String, u64>,
}

impl RrdLog {
    pub fn create(path: &Path, setup: &str, start_ns: u64, image_hz: f64) -> anyhow::Result<Self> {
        let rec = rerun::RecordingStreamBuilder::new("foresight")
            .recording_name(setup.to_string())
            .save(path)
            .with_context(|| format!("cannot create the rerun recording {}", path.display()))?;
        let image_period_ns = if image_hz > 0.0 { (1e9 / image_hz) as u64 } else { u64::MAX };
        Ok(Self { rec, start_ns, image_period_ns, last_image_ns: HashMap::new() })
    }

    fn at(&self, t_ns: u64) {
        self.rec.set_duration_secs("time", foresight_runtime::clock::seconds_since(self.start_ns, t_ns));
    }

    /// Joint positions of an arm (leader or follower) under `arms/<name>/q<j>`.
    pub fn joints(&self, arm: &str, t_ns: u64, q: &[f32]) -> anyhow::Result<()> {
        self.at(t_ns);
        for (j, v) in q.iter().enumerate() {
            self.rec.log(format!("arms/{arm}/q{j}"), &rerun::Scalars::single(*v as f64))?;
        }
        Ok(())
    }

    /// A camera frame, at most `image_hz` per camera (raw RGB is large).
    pub fn image(&mut self, camera: &str, t_ns: u64, width: u32, height: u32, rgb: &[u8]) -> anyhow::Result<()> {
        if self.image_due(camera, t_ns) {
            self.rec.log(format!("cameras/{camera}"), &rerun::Image::from_rgb24(rgb.to_vec(), [width, height]))?;
        }
        Ok(())
    }

    /// A depth frame (u16 mm, little endian), at most `image_hz` per stream.
    pub fn depth(&mut self, stream: &str, t_ns: u64, width: u32, height: u32, mm: &[u8]) -> anyhow::Result<()> {
        if self.image_due(stream, t_ns) {
            let image = rerun::DepthImage::from_gray16(mm.to_vec(), [width, height]).with_meter(1000.0);
            self.rec.log(format!("cameras/{stream}"), &image)?;
        }
        Ok(())
    }

    /// Whether `stream`'s frame at `t_ns` is logged; if so, the clock is set to it.
    fn image_due(&mut self, stream: &str, t_ns: u64) -> bool {
        let last = self.last_image_ns.get(stream).copied();
        if last.is_some_and(|l| t_ns < l.saturating_add(self.image_period_ns)) {
            return false;
        }
        self.last_image_ns.insert(stream.to_string(), t_ns);
        self.at(t_ns);
        true
    }

    /// The policy's imagined future frames (RGB, back to back), side by side
    /// in one strip at the observation's time under `policy/imagined`, and
    /// each frame at the time it imagines under `policy/imagined_frame`.
    pub fn imagined(&self, h: &foresight_runtime::msg::ImaginedHeader, rgb: &[u8]) -> anyhow::Result<()> {
        self.future_frames(h, rgb, "policy/imagined", "policy/imagined_frame")
    }

    /// The real frames at an imagination's times, the same way beside it:
    /// `policy/real_future` and `policy/real_frame`.
    pub fn real_future(&self, h: &foresight_runtime::msg::ImaginedHeader, rgb: &[u8]) -> anyhow::Result<()> {
        self.future_frames(h, rgb, "policy/real_future", "policy/real_frame")
    }

    fn future_frames(
        &self,
        h: &foresight_runtime::msg::ImaginedHeader,
        rgb: &[u8],
        strip: &str,
        each: &str,
    ) -> anyhow::Result<()> {
        let (w, ht, n) = (h.width as usize, h.height as usize, h.frames as usize);
        if rgb.len() < n * w * ht * 3 || n == 0 {
            anyhow::bail!("a `{strip}` sample has {} bytes for {n} frames of {w}×{ht}", rgb.len());
        }
        let frames: Vec<&[u8]> = rgb.chunks(w * ht * 3).take(n).collect();
        self.strip(strip, h.observation_ns, w, ht, &frames)?;
        for (i, frame) in frames.iter().enumerate() {
            self.at(h.observation_ns + (i as u64 + 1) * h.frame_period_ns);
            self.rec.log(each, &rerun::Image::from_rgb24(frame.to_vec(), [w as u32, ht as u32]))?;
        }
        Ok(())
    }

    /// One imagination's PSNR per horizon frame, each at its frame's time.
    pub fn imagination_scores(
        &self,
        observation_ns: u64,
        period_ns: u64,
        s: &foresight_runtime::msg::ImaginationScores,
    ) -> anyhow::Result<()> {
        for i in 0..s.frames() {
            let t = observation_ns + (i as u64 + 1) * period_ns;
            self.scalar("policy/imagination_psnr/imagined", t, s.imagined_db[i])?;
            self.scalar("policy/imagination_psnr/floor", t, s.floor_db[i])?;
            if let Some(c) = s.ceiling_db.get(i) {
                self.scalar("policy/imagination_psnr/ceiling", t, *c)?;
            }
            let moving = [
                ("imagined", s.imagined_moving_db.get(i)),
                ("floor", s.floor_moving_db.get(i)),
                ("ceiling", s.ceiling_moving_db.get(i)),
            ];
            for (name, v) in moving {
                if let Some(Some(v)) = v {
                    self.scalar(&format!("policy/imagination_psnr_moving/{name}"), t, *v)?;
                }
            }
        }
        Ok(())
    }

    /// Frames of `width`×`height` side by side in one image.
    pub fn strip(&self, entity: &str, t_ns: u64, width: usize, height: usize, frames: &[&[u8]]) -> anyhow::Result<()> {
        let n = frames.len();
        let mut strip = vec![0u8; n * width * height * 3];
        for (i, frame) in frames.iter().enumerate() {
            for y in 0..height {
                let dst = (y * n * width + i * width) * 3;
                strip[dst..dst + width * 3].copy_from_slice(&frame[y * width * 3..(y + 1) * width * 3]);
            }
        }
        self.at(t_ns);
        self.rec.log(entity, &rerun::Image::from_rgb24(strip, [(n * width) as u32, height as u32]))?;
        Ok(())
    }

    /// One 3-D polyline (m, world frame).
    pub fn path3d(&self, entity: &str, t_ns: u64, points: &[[f32; 3]]) -> anyhow::Result<()> {
        self.at(t_ns);
        self.rec.log(entity, &rerun::LineStrips3D::new([points.to_vec()]))?;
        Ok(())
    }

    pub fn scalar(&self, entity: &str, t_ns: u64, v: f64) -> anyhow::Result<()> {
        self.at(t_ns);
        self.rec.log(entity, &rerun::Scalars::single(v))?;
        Ok(())
    }

    pub fn event(&self, t_ns: u64, text: &str) -> anyhow::Result<()> {
        self.at(t_ns);
        self.rec.log("events", &rerun::TextLog::new(text.to_string()))?;
        Ok(())
    }

    pub fn finish(self) -> anyhow::Result<()> {
        self.rec.flush_blocking().context("cannot finish the rerun recording")?;
        Ok(())
    }
}
