//! The console's side of a recording: operator commands to the recorder,
//! its status into events and the report.

use foresight_runtime::bus::{topic, Bus, Publisher, Subscriber};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{recorder_state, RecorderControl, RecorderStatus};

use crate::report::RecordingReport;

pub struct Recording {
    dir: String,
    status: Subscriber<RecorderStatus>,
    control: Publisher<RecorderControl>,
    latest: Option<RecorderStatus>,
    /// Episodes that were recording when the recorder died.
    lost: u32,
}

/// What changed since the last poll.
pub struct RecordingNews {
    /// Episodes saved since the last poll (each gets its event), and the last save time.
    pub saved: Vec<u32>,
    pub last_save_s: f32,
    pub done: bool,
    pub failed: bool,
    /// When the newest status was published.
    pub heard_ns: Option<u64>,
}

impl Recording {
    pub fn new(bus: &Bus, dir: &std::path::Path) -> anyhow::Result<Self> {
        Ok(Self {
            dir: dir.display().to_string(),
            status: bus.subscriber(topic::RECORDER_STATUS)?,
            control: bus.publisher(topic::RECORDER_CONTROL)?,
            latest: None,
            lost: 0,
        })
    }

    pub fn command(&mut self, mut c: RecorderControl) -> anyhow::Result<()> {
        c.header.timestamp_ns = now_ns();
        self.control.publish(c)?;
        Ok(())
    }

    pub fn poll(&mut self) -> anyhow::Result<RecordingNews> {
        let mut news =
            RecordingNews { saved: Vec::new(), last_save_s: 0.0, done: false, failed: false, heard_ns: None };
        while let Some(s) = self.status.try_recv()? {
            let before = self.latest.map_or(0, |l| l.saved);
            news.saved.extend(before + 1..=s.saved);
            news.last_save_s = s.last_save_s;
            news.done |= s.state == recorder_state::DONE;
            news.failed |= s.state == recorder_state::FAILED;
            news.heard_ns = Some(s.header.publish_ns);
            self.latest = Some(s);
        }
        Ok(news)
    }

    /// The recorder's process died: the episode it was recording, if any, is
    /// lost (its restarted successor goes on with the next one).
    pub fn recorder_down(&mut self) -> Option<u32> {
        let s = self.latest.as_mut()?;
        if s.state != recorder_state::RECORDING {
            return None;
        }
        s.state = recorder_state::RESETTING;
        self.lost += 1;
        Some(s.episode)
    }

    pub fn report(&self) -> RecordingReport {
        let state = match self.latest.map(|s| s.state) {
            Some(recorder_state::RECORDING) => "recording",
            Some(recorder_state::RESETTING) => "resetting",
            Some(recorder_state::DONE) => "done",
            Some(recorder_state::FAILED) => "failed",
            _ => "not started",
        };
        RecordingReport {
            dir: self.dir.clone(),
            episodes_saved: self.latest.map_or(0, |s| s.saved),
            last_save_s: self.latest.map_or(0.0, |s| s.last_save_s),
            episodes_lost: self.lost,
            state,
        }
    }
}
