//! What the recorder makes of a simulated run: which sim episode to record
//! ([`SimEpisodes`]), and its rows, step by step ([`SimRows`]): each sim step with its own arm
//! states and camera frames (matched on the step's stamp, which the sim puts
//! on all of them), and as its action the last command each arm was sent
//! before the next step. The recorder reads the bus in batches whenever it
//! falls behind the sim; taking the newest of everything, as it did, gave a
//! batch's rows the same state and action (on scripted demonstrations, 3 %
//! of the states and 12 % of the actions repeated the row before).

use std::collections::VecDeque;

use foresight_drivers::sim::EPISODE_STEPS;
use foresight_runtime::bus::{topic, Bus, Subscriber};
use foresight_runtime::msg::{ArmCommand, ArmState, SimStatus};

/// One row: the sim's time, the followers' joints, the commands that
/// followed, one frame per camera.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRow {
    pub t_ns: u64,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub images: Vec<Vec<u8>>,
}

/// A step waiting for its action (the commands sent before the next step).
#[derive(Debug)]
struct Held {
    t_ns: u64,
    state: Vec<Vec<f32>>,
    images: Vec<Vec<u8>>,
}

#[derive(Debug)]
pub struct SimRows {
    states: Vec<VecDeque<ArmState>>,
    commands: Vec<VecDeque<ArmCommand>>,
    frames: Vec<VecDeque<(u64, Vec<u8>)>>,
    held: Option<Held>,
    last_action: Vec<Option<Vec<f32>>>,
    last_images: Vec<Option<Vec<u8>>>,
    /// Steps whose frame of some camera had already left its queue.
    pub missed_frames: u64,
}

impl SimRows {
    /// Messages kept per queue while nothing asks for them.
    const KEEP: usize = 64;

    pub fn new(arms: usize, cameras: usize) -> Self {
        Self {
            states: vec![VecDeque::new(); arms],
            commands: vec![VecDeque::new(); arms],
            frames: vec![VecDeque::new(); cameras],
            held: None,
            last_action: vec![None; arms],
            last_images: vec![None; cameras],
            missed_frames: 0,
        }
    }

    pub fn state(&mut self, arm: usize, s: ArmState) {
        push(&mut self.states[arm], s);
    }

    pub fn command(&mut self, arm: usize, c: ArmCommand) {
        // A hold carries no positions: the last target stands.
        if c.joint_count > 0 {
            push(&mut self.commands[arm], c);
        }
    }

    pub fn frame(&mut self, camera: usize, stamp: u64, rgb: Vec<u8>) {
        push(&mut self.frames[camera], (stamp, rgb));
    }

    /// A new episode: the held step belongs to the last one.
    pub fn reset(&mut self) {
        self.held = None;
    }

    /// The sim took a step at sim time `t_ns`, its messages stamped `stamp`,
    /// its status published at `status_ns`. Returns the step before it,
    /// whose action is now known. Every message of the step must be queued
    /// already (read the status first, then the queues).
    pub fn step(&mut self, t_ns: u64, stamp: u64, status_ns: u64) -> Option<SimRow> {
        let row = self.release(Some(status_ns));
        let mut state = Vec::with_capacity(self.states.len());
        for q in &mut self.states {
            while q.front().is_some_and(|s| s.header.timestamp_ns < stamp) {
                q.pop_front();
            }
            match q.front().filter(|s| s.header.timestamp_ns == stamp) {
                Some(s) => state.push(s.positions().to_vec()),
                // No state of this step: it cannot be a row.
                None => return row,
            }
        }
        let mut images = Vec::with_capacity(self.frames.len());
        for (q, last) in self.frames.iter_mut().zip(&mut self.last_images) {
            while q.front().is_some_and(|(s, _)| *s < stamp) {
                q.pop_front();
            }
            match q.front().filter(|(s, _)| *s == stamp) {
                Some((_, f)) => *last = Some(f.clone()),
                None => self.missed_frames += 1,
            }
            images.push(last.clone()?);
        }
        self.held = Some(Held { t_ns, state, images });
        row
    }

    /// The episode is over: its last step, with the newest commands.
    pub fn finish(&mut self) -> Option<SimRow> {
        self.release(None)
    }

    /// The held step as a row, its action the last command sent to each arm
    /// before `before_ns` (all of them when None), else the last one known,
    /// else its own state.
    fn release(&mut self, before_ns: Option<u64>) -> Option<SimRow> {
        let held = self.held.take()?;
        let mut action = Vec::new();
        for (i, q) in self.commands.iter_mut().enumerate() {
            while q.front().is_some_and(|c| before_ns.is_none_or(|b| c.header.publish_ns <= b)) {
                let c = q.pop_front().expect("checked");
                self.last_action[i] = Some(c.positions().to_vec());
            }
            action.extend_from_slice(self.last_action[i].as_deref().unwrap_or(&held.state[i]));
        }
        Some(SimRow { t_ns: held.t_ns, state: held.state.concat(), action, images: held.images })
    }
}

fn push<T>(q: &mut VecDeque<T>, v: T) {
    if q.len() == SimRows::KEEP {
        q.pop_front();
    }
    q.push_back(v);
}

/// A simulated setup's episodes: one recorded episode per sim episode, one
/// row per sim step, stamped with the sim's clock (steps × period), so the
/// data is right however fast or slow the sim runs.
pub struct SimEpisodes {
    status: Subscriber<SimStatus>,
    pub period_ns: u64,
    /// The sim episode being recorded, and the last one recorded.
    current: Option<u32>,
    done: Option<u32>,
    last_step: u32,
    pending: Option<SimStatus>,
}

impl SimEpisodes {
    pub fn new(bus: &Bus, control_hz: f64) -> anyhow::Result<Self> {
        Ok(Self {
            status: bus.subscriber(topic::SIM_STATUS)?,
            period_ns: (1e9 / control_hz) as u64,
            current: None,
            done: None,
            last_step: 0,
            pending: None,
        })
    }

    /// The status put back last, else the next one on the bus.
    fn next(&mut self) -> anyhow::Result<Option<SimStatus>> {
        match self.pending.take() {
            Some(s) => Ok(Some(s)),
            None => Ok(self.status.try_recv()?),
        }
    }

    /// True once a sim episode this recorder has not recorded is under way.
    pub fn next_episode_began(&mut self) -> anyhow::Result<bool> {
        while let Some(s) = self.next()? {
            if s.episode != u32::MAX && Some(s.episode) != self.done && (s.step as usize) <= 1 {
                self.current = Some(s.episode);
                self.last_step = 0;
                // This step is the episode's first row.
                self.pending = Some(s);
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// The statuses of the steps taken since the last call, and whether the
    /// episode is over (all its steps, or the sim moved on).
    pub fn steps(&mut self) -> anyhow::Result<(Vec<SimStatus>, bool)> {
        let mut out = Vec::new();
        while let Some(s) = self.next()? {
            if Some(s.episode) != self.current {
                self.pending = Some(s);
                self.done = self.current;
                return Ok((out, true));
            }
            if s.step > self.last_step {
                out.push(s);
                self.last_step = s.step;
            }
            if s.step as usize > EPISODE_STEPS {
                self.done = self.current;
                return Ok((out, true));
            }
        }
        Ok((out, false))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(stamp: u64, v: f32) -> ArmState {
        let mut s = ArmState::new(&[v, v]);
        s.header.timestamp_ns = stamp;
        s
    }

    fn command(published: u64, v: f32) -> ArmCommand {
        let mut c = ArmCommand::position_target(&[v, v]);
        c.header.publish_ns = published;
        c
    }

    #[test]
    fn a_batch_of_steps_gets_each_steps_own_state_frame_and_action() {
        let mut rows = SimRows::new(1, 1);
        // Three steps, read in one batch: stamps 10, 20, 30; statuses
        // published at 11, 21, 31; commands at 15 and 25 (after steps 10 and 20).
        for (stamp, v) in [(10, 1.0), (20, 2.0), (30, 3.0)] {
            rows.state(0, state(stamp, v));
            rows.frame(0, stamp, vec![v as u8; 3]);
        }
        rows.command(0, command(15, 1.5));
        rows.command(0, command(25, 2.5));
        assert_eq!(rows.step(0, 10, 11), None, "the first step waits for its action");
        let r = rows.step(20, 20, 21).unwrap();
        assert_eq!(
            (r.t_ns, r.state.clone(), r.action.clone(), r.images.clone()),
            (0, vec![1.0; 2], vec![1.5; 2], vec![vec![1; 3]])
        );
        let r = rows.step(40, 30, 31).unwrap();
        assert_eq!((r.state.clone(), r.action.clone(), r.images[0][0]), (vec![2.0; 2], vec![2.5; 2], 2));
        // The last step takes the newest command (none came after it: the one before).
        let r = rows.finish().unwrap();
        assert_eq!((r.t_ns, r.state.clone(), r.action.clone()), (40, vec![3.0; 2], vec![2.5; 2]));
        assert_eq!(rows.missed_frames, 0);
        assert_eq!(rows.finish(), None);
    }

    #[test]
    fn a_lost_frame_repeats_the_last_and_is_counted() {
        let mut rows = SimRows::new(1, 1);
        rows.state(0, state(10, 1.0));
        rows.frame(0, 10, vec![1; 3]);
        rows.state(0, state(20, 2.0));
        rows.step(0, 10, 11);
        let r = rows.step(20, 20, 21).unwrap();
        assert_eq!(r.action, vec![1.0; 2], "no command yet: the state stands in");
        let r = rows.finish().unwrap();
        assert_eq!((r.images[0].clone(), rows.missed_frames), (vec![1; 3], 1));
    }

    #[test]
    fn a_new_episode_drops_the_held_step() {
        let mut rows = SimRows::new(1, 0);
        rows.state(0, state(10, 1.0));
        rows.step(0, 10, 11);
        rows.reset();
        assert_eq!(rows.finish(), None);
    }
}
