//! The console's end of run: stream checks and the report's parts.

use std::collections::BTreeMap;

use foresight_runtime::bus::StreamStats;
use foresight_runtime::clock::now_ns;

use super::{Console, ConsoleSummary};
use crate::report::StreamReport;

impl Console {
    pub(super) fn summary(&mut self) -> anyhow::Result<ConsoleSummary> {
        let now = now_ns();
        let checks = self.setup.checks.clone();
        let stall_ns = checks.stall_ms * 1_000_000;
        let mut all: Vec<(StreamStats, bool, String)> = Vec::new();
        all.extend(self.cameras.iter().map(|c| (c.frames.stats().clone(), true, c.node.clone())));
        all.extend(self.leaders.iter().map(|l| (l.states.stats().clone(), false, l.node.clone())));
        all.extend(self.followers.iter().map(|f| (f.states.stats().clone(), false, f.node.clone())));
        let mut streams = BTreeMap::new();
        let mut failures = std::mem::take(&mut self.failures);
        for f in self.followers.iter().filter(|f| f.fault_reported) {
            failures.push(format!("arm `{}` ended the run with a device fault (see its log)", f.name));
        }
        // Across a link, the world's own console checks tracking and drops.
        for (st, is_camera, node) in all.into_iter().map(|(st, c, n)| (st, c && !self.serving, n)) {
            let down = self.downtime.get(&node).cloned().unwrap_or_default();
            let excused = |a: u64, b: u64| down.iter().any(|&(d, u)| d <= b && u >= a);
            if st.messages == 0 {
                failures.push(format!("stream `{}` never delivered a message", st.service));
            } else {
                for &(a, b) in &st.long_gaps {
                    if b - a > stall_ns && !excused(a, b) {
                        failures.push(format!(
                            "stream `{}` stalled for {:.0} ms at t = {:.2} s (limit checks.stall_ms = {})",
                            st.service,
                            (b - a) as f64 / 1e6,
                            self.t_s(a),
                            checks.stall_ms
                        ));
                    }
                }
                if now - st.last_ns > stall_ns && !excused(st.last_ns, now) {
                    failures.push(format!(
                        "stream `{}` went silent {:.0} ms before the end",
                        st.service,
                        (now - st.last_ns) as f64 / 1e6
                    ));
                }
            }
            if is_camera && st.drops() > checks.max_camera_drops {
                failures.push(format!(
                    "camera stream `{}` dropped {} frames (limit checks.max_camera_drops = {})",
                    st.service,
                    st.drops(),
                    checks.max_camera_drops
                ));
            }
            streams.insert(
                st.service.clone(),
                StreamReport {
                    messages: st.messages,
                    rate_hz: st.rate_hz(),
                    drops: st.drops(),
                    latency_us: st.latency.summary(),
                    age_us: st.age.summary(),
                    max_gap_ms: st.max_gap_ns as f64 / 1e6,
                    publisher: node,
                },
            );
        }
        let mut teleop = BTreeMap::new();
        for p in &mut self.pairs {
            if p.tracking.samples > 0 {
                p.tracking.mean_error_rad = p.error_sum / p.tracking.samples as f64;
            }
            if p.tracking.max_error_rad > checks.max_tracking_error as f64 {
                failures.push(format!(
                    "follower `{}` trailed leader `{}` by up to {:.3} rad (limit checks.max_tracking_error = {})",
                    p.tracking.follower, p.tracking.leader, p.tracking.max_error_rad, checks.max_tracking_error
                ));
            }
            let key = format!("{}->{}", p.tracking.leader, p.tracking.follower);
            teleop.insert(key, std::mem::take(&mut p.tracking));
        }
        if let Some(rrd) = self.rrd.take() {
            rrd.finish()?;
        }
        let task = self.episodes.as_ref().map(|e| e.report());
        let recording = self.recording.as_ref().map(|r| r.report());
        let entered_policy = self.policy.as_ref().is_some_and(|p| p.entered);
        let policy = self.policy.as_mut().map(|p| p.report());
        if let Some(p) = &policy {
            if entered_policy && p.chunks == 0 {
                failures.push("the run was in policy mode but the policy published no action chunk".into());
            }
        }
        let imagination = self.policy.as_ref().and_then(|p| p.imagination());
        let camera_sync = self.camera_sync.as_ref().map(|c| c.report());
        let bridges = self.links.iter().map(|l| (l.name.clone(), l.report())).collect();
        Ok(ConsoleSummary {
            bridges,
            camera_sync,
            task,
            policy,
            imagination,
            streams,
            teleop,
            recording,
            events: std::mem::take(&mut self.events),
            failures,
        })
    }
}
