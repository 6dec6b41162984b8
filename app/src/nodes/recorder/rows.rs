//! The recorder's inputs: the latest frame of each camera and state and
//! command of each follower, and the rows made of them (at the first
//! camera's capture times, or a sim's steps).

use std::time::Duration;

use foresight_data::v3::EpisodeRecorder;
use foresight_runtime::bus::{SliceSample, SliceSubscriber, Subscriber, WakeListener};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{ArmCommand, ArmState, FrameHeader};

use super::sim_rows::{SimEpisodes, SimRow, SimRows};

pub(super) struct Camera {
    pub(super) frames: SliceSubscriber<FrameHeader>,
    pub(super) latest: Option<Vec<u8>>,
    /// The latest frame's capture time.
    pub(super) latest_ns: u64,
    /// Its frame period.
    pub(super) period_ns: u64,
}

impl Camera {
    fn keep(&mut self, f: &SliceSample<FrameHeader>) {
        self.latest = Some(f.bytes().to_vec());
        self.latest_ns = f.header().header.timestamp_ns;
    }
}

pub(super) struct Arm {
    pub(super) states: Subscriber<ArmState>,
    pub(super) commands: Subscriber<ArmCommand>,
    pub(super) state: Option<Vec<f32>>,
    pub(super) action: Option<Vec<f32>>,
}

/// Whether the episode's data reached its end, or the dataset's error (the
/// recording fails, what was saved stays); the outer error is the bus's.
pub(super) type Recorded = anyhow::Result<bool>;

/// A simulated episode's new steps into `ep`; whether the sim's episode is over.
pub(super) fn record_sim_steps(
    sim: &mut SimEpisodes,
    ep: &mut EpisodeRecorder,
    sim_rows: &mut SimRows,
    cameras: &mut [Camera],
    arms: &mut [Arm],
    wake: &WakeListener,
) -> anyhow::Result<Recorded> {
    wake.wait(Duration::from_millis(5));
    // Statuses first: every message of their steps is queued by then.
    let (steps, over) = sim.steps()?;
    if let Some(st) = steps.first() {
        ep.set_sim_seed(st.seed);
    }
    feed(sim_rows, cameras, arms)?;
    let period = sim.period_ns;
    let mut done: Vec<SimRow> = steps
        .iter()
        .filter_map(|st| sim_rows.step(st.step as u64 * period, st.header.timestamp_ns, st.header.publish_ns))
        .collect();
    if over {
        done.extend(sim_rows.finish());
    }
    for row in done {
        let images: Vec<&[u8]> = row.images.iter().map(|f| f.as_slice()).collect();
        if let Err(e) = ep.add_frame(row.t_ns, &row.state, &row.action, &images) {
            return Ok(Err(e.into()));
        }
    }
    Ok(Ok(over))
}

/// Rows at the first camera's capture times (or the node's clock) into
/// `ep`, from `start_ns` until `end_ns`; whether a row reached `end_ns`.
pub(super) fn record_rows(
    ep: &mut EpisodeRecorder,
    rows: Vec<(u64, Option<Vec<u8>>)>,
    start_ns: u64,
    end_ns: u64,
    cameras: &mut [Camera],
    arms: &[Arm],
) -> anyhow::Result<Recorded> {
    for (t, first) in rows {
        // Frames captured before the episode began (queued while it was set up) belong to the reset.
        if t < start_ns {
            continue;
        }
        if t >= end_ns {
            return Ok(Ok(true));
        }
        if let Some(bytes) = first {
            cameras[0].latest = Some(bytes);
            cameras[0].latest_ns = t;
        }
        let (Some(state), Some(images)) = (joined(arms, |a| a.state.as_deref()), images(cameras)) else {
            continue;
        };
        let action = joined(arms, |a| a.action.as_deref().or(a.state.as_deref())).unwrap_or_else(|| state.clone());
        if let Err(e) = ep.add_frame(t, &state, &action, &images) {
            return Ok(Err(e.into()));
        }
        // A camera whose newest frame is a period and a half older than the
        // row has stopped delivering: its frame in this row is stale.
        if cameras[1..].iter().any(|c| c.latest_ns + c.period_ns * 3 / 2 < t) {
            ep.note_stale_camera_frame();
        }
    }
    Ok(Ok(false))
}

/// Keeps the latest of everything (between episodes).
pub(super) fn drain(cameras: &mut [Camera], arms: &mut [Arm]) -> anyhow::Result<()> {
    for c in cameras.iter_mut() {
        if let Some(f) = c.frames.latest()? {
            c.keep(&f);
        }
    }
    poll_arms(arms)
}

fn poll_arms(arms: &mut [Arm]) -> anyhow::Result<()> {
    for a in arms.iter_mut() {
        if let Some(s) = a.states.latest()? {
            a.state = Some(s.positions().to_vec());
        }
        if let Some(c) = a.commands.latest()? {
            if c.joint_count > 0 {
                a.action = Some(c.positions().to_vec());
            }
        }
    }
    Ok(())
}

/// New frames of the first camera are rows: their capture times. A row
/// waits for the other cameras' frames of its instant (cameras at one rate
/// capture together, `Ticker::aligned`, but deliver a little apart), at
/// most a period; the arms are brought up to date first.
pub(super) struct PendingRows {
    frames: std::collections::VecDeque<(u64, Vec<u8>)>,
    period_ns: u64,
}

impl PendingRows {
    pub(super) fn new(fps: f64) -> Self {
        Self { frames: Default::default(), period_ns: (1e9 / fps.max(1.0)) as u64 }
    }

    /// Whether the row at `t` can be made: every other camera (latest
    /// capture, period) has a frame from within half its period before it,
    /// or the row has waited a period.
    fn ready(&self, t: u64, others: &[(u64, u64)], now: u64) -> bool {
        let arrived = others.iter().all(|(latest, period)| latest + period / 2 >= t);
        arrived || now >= t + self.period_ns
    }
}

pub(super) fn poll_rows(
    cameras: &mut [Camera],
    arms: &mut [Arm],
    pending: &mut PendingRows,
) -> anyhow::Result<Vec<(u64, Option<Vec<u8>>)>> {
    poll_arms(arms)?;
    for c in cameras.iter_mut().skip(1) {
        if let Some(f) = c.frames.latest()? {
            c.keep(&f);
        }
    }
    // Usually one; more if this loop fell behind.
    while let Some(f) = cameras[0].frames.try_recv()? {
        pending.frames.push_back((f.header().header.timestamp_ns, f.bytes().to_vec()));
    }
    let mut rows = Vec::new();
    let now = now_ns();
    let others: Vec<(u64, u64)> = cameras[1..].iter().map(|c| (c.latest_ns, c.period_ns)).collect();
    while let Some(&(t, _)) = pending.frames.front() {
        if !pending.ready(t, &others, now) {
            break;
        }
        let (t, bytes) = pending.frames.pop_front().expect("checked");
        rows.push((t, Some(bytes)));
    }
    Ok(rows)
}

fn joined(arms: &[Arm], get: impl Fn(&Arm) -> Option<&[f32]>) -> Option<Vec<f32>> {
    let mut v = Vec::new();
    for a in arms {
        v.extend_from_slice(get(a)?);
    }
    Some(v)
}

fn images(cameras: &[Camera]) -> Option<Vec<&[u8]>> {
    cameras.iter().map(|c| c.latest.as_deref()).collect()
}

/// Everything queued for the sim's rows.
pub(super) fn feed(rows: &mut SimRows, cameras: &mut [Camera], arms: &mut [Arm]) -> anyhow::Result<()> {
    for (i, a) in arms.iter_mut().enumerate() {
        while let Some(s) = a.states.try_recv()? {
            a.state = Some(s.positions().to_vec());
            rows.state(i, s);
        }
        while let Some(c) = a.commands.try_recv()? {
            rows.command(i, c);
        }
    }
    for (i, c) in cameras.iter_mut().enumerate() {
        while let Some(f) = c.frames.try_recv()? {
            rows.frame(i, f.header().header.timestamp_ns, f.bytes().to_vec());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::PendingRows;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_row_waits_for_the_other_cameras_frames_of_its_instant_at_most_a_period() {
        let p = PendingRows::new(30.0);
        let t = 1_000 * MS;
        // The others' latest are the previous instant's: wait.
        let period = 33 * MS;
        assert!(!p.ready(t, &[(t - 33 * MS, period), (t, period)], t + MS));
        // Both delivered this instant's (a little after or before t): go.
        assert!(p.ready(t, &[(t + MS, period), (t - MS, period)], t + 2 * MS));
        // A 15 fps camera's frame 30 ms before is its nearest.
        assert!(p.ready(t, &[(t - 30 * MS, 2 * period)], t + MS));
        // A camera that stalls holds a row a period at most.
        assert!(p.ready(t, &[(t - 200 * MS, period), (t, period)], t + 34 * MS));
        assert!(p.ready(t, &[], t));
    }
}
