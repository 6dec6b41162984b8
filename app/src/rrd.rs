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
        self.rec.set_duration_secs("time", t_ns.saturating_sub(self.start_ns) as f64 / 1e9);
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
        let last = self.last_image_ns.get(camera).copied();
        if last.is_some_and(|l| t_ns < l.saturating_add(self.image_period_ns)) {
            return Ok(());
        }
        self.last_image_ns.insert(camera.to_string(), t_ns);
        self.at(t_ns);
        self.rec.log(format!("cameras/{camera}"), &rerun::Image::from_rgb24(rgb.to_vec(), [width, height]))?;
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
