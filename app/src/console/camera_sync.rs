//! How far apart in time a setup's cameras see the world: for each frame of
//! the first camera, the frame of every other camera nearest to it in
//! capture time, and the spread of that set (newest − oldest capture). A
//! frame is judged once the others have had a period to deliver theirs.

use std::collections::VecDeque;

use foresight_runtime::stats::LatencySamples;
use serde::Serialize;

/// Capture times kept per camera: enough to find the nearest frame across
/// different rates and a late delivery.
const HISTORY: usize = 8;

/// The report's `camera_sync` section.
#[derive(Debug, Clone, Serialize)]
pub struct CameraSyncReport {
    /// The first camera, whose frames the sets are built around.
    pub reference: String,
    pub cameras: Vec<String>,
    /// Frame sets measured.
    pub sets: u64,
    /// Capture-time spread of a set, ms.
    pub skew_ms: foresight_runtime::stats::LatencySummary,
}

pub struct CameraSync {
    names: Vec<String>,
    /// Per camera, its latest capture times, oldest first.
    captures: Vec<VecDeque<u64>>,
    /// Reference frames waiting for the others' frames, oldest first.
    pending: VecDeque<u64>,
    /// How long a reference frame waits before it is judged: one period of
    /// the slowest camera.
    wait_ns: u64,
    skew: LatencySamples,
    sets: u64,
}

impl CameraSync {
    /// `cameras`: names and frame rates, the reference first. None with
    /// fewer than two cameras.
    pub fn new(cameras: &[(String, f64)]) -> Option<Self> {
        if cameras.len() < 2 {
            return None;
        }
        let slowest = cameras.iter().map(|(_, fps)| *fps).fold(f64::INFINITY, f64::min);
        Some(Self {
            names: cameras.iter().map(|(n, _)| n.clone()).collect(),
            captures: vec![VecDeque::with_capacity(HISTORY); cameras.len()],
            pending: VecDeque::new(),
            wait_ns: (1e9 / slowest.max(1.0)) as u64,
            skew: LatencySamples::default(),
            sets: 0,
        })
    }

    /// Camera `i` delivered a frame captured at `capture_ns`; `now_ns` is now.
    pub fn frame(&mut self, i: usize, capture_ns: u64, now_ns: u64) {
        let history = &mut self.captures[i];
        if history.len() == HISTORY {
            history.pop_front();
        }
        history.push_back(capture_ns);
        if i == 0 {
            self.pending.push_back(capture_ns);
        }
        self.judge(now_ns);
    }

    fn judge(&mut self, now_ns: u64) {
        while let Some(&t) = self.pending.front() {
            if now_ns < t + self.wait_ns {
                return;
            }
            self.pending.pop_front();
            let nearest: Option<Vec<u64>> =
                self.captures[1..].iter().map(|h| h.iter().copied().min_by_key(|c| c.abs_diff(t))).collect();
            // A camera with no frame yet (still starting): no set.
            let Some(nearest) = nearest else { continue };
            let (lo, hi) = nearest.iter().fold((t, t), |(lo, hi), c| (lo.min(*c), hi.max(*c)));
            self.skew.record_us((hi - lo) as f64 / 1e3);
            self.sets += 1;
        }
    }

    pub fn report(&self) -> CameraSyncReport {
        let us = self.skew.summary();
        CameraSyncReport {
            reference: self.names[0].clone(),
            cameras: self.names.clone(),
            sets: self.sets,
            skew_ms: foresight_runtime::stats::LatencySummary {
                p50: us.p50 / 1e3,
                p99: us.p99 / 1e3,
                max: us.max / 1e3,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn sync(offsets_ms: &[u64], fps: f64, frames: u64) -> CameraSyncReport {
        let names: Vec<(String, f64)> = (0..offsets_ms.len()).map(|i| (format!("c{i}"), fps)).collect();
        let mut s = CameraSync::new(&names).unwrap();
        let period = (1e9 / fps) as u64;
        for k in 0..frames {
            for (i, off) in offsets_ms.iter().enumerate() {
                let t = 1_000 * MS + k * period + off * MS;
                // Delivered 2 ms after capture.
                s.frame(i, t, t + 2 * MS);
            }
        }
        s.report()
    }

    #[test]
    fn cameras_in_phase_have_no_skew_and_offsets_show() {
        let r = sync(&[0, 0, 0, 0], 30.0, 60);
        assert!(r.sets >= 55, "{r:?}");
        assert_eq!(r.skew_ms.max, 0.0);
        // 0, +5 and +12 ms: the set spans 12 ms.
        let r = sync(&[0, 5, 12], 30.0, 60);
        assert!((r.skew_ms.p50 - 12.0).abs() < 1e-6, "{r:?}");
        // +25 ms at 30 fps is nearer the previous frame: −8.3 ms.
        let r = sync(&[0, 25], 30.0, 60);
        assert!((r.skew_ms.p50 - (100.0 / 3.0 - 25.0)).abs() < 1e-3, "{r:?}");
    }

    #[test]
    fn one_camera_has_no_skew_to_measure() {
        assert!(CameraSync::new(&[("top".into(), 30.0)]).is_none());
    }
}
