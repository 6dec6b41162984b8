//! The recorder's episode phases, apart from its bus and its dataset
//! writer: record an episode, reset, record the next, until the operator
//! stops, the run's target is saved, or the run ends. The node gathers what
//! happened ([`Inputs`]) and [`EpisodePhases::tick`] says what to do with
//! the episode in hand ([`Step`]); saving runs in the background and is
//! reported back with [`EpisodePhases::saved`].
//!
//! | phase | next | stop | rerecord | discard |
//! |---|---|---|---|---|
//! | recording | save, reset | save, done | discard, reset | discard, done |
//! | resetting | start now (wall clock) | done | – | done |
//! | done | – | – | – | – |
//!
//! An episode that ends with no frame is discarded, never saved. A
//! simulated episode begins and ends with the sim's; on the wall clock an
//! episode lasts `episode_s` and a reset `reset_s`.

use crate::msg::recorder_command;

/// What the recorder is told once, at the start.
#[derive(Debug, Clone)]
pub struct EpisodePlan {
    pub episode_s: f64,
    pub reset_s: f64,
    /// Stop once the run has saved this many.
    pub episodes: Option<u32>,
    /// Episodes follow a sim's: one begins when the sim's does.
    pub sim: bool,
    /// Throw away an episode in which a camera stopped delivering, instead
    /// of keeping it with the stale rows counted.
    pub discard_camera_loss: bool,
}

/// An operator's command to the recorder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// End this episode and keep it; during a reset, start the next now.
    Next,
    /// Keep this episode and record no more.
    Stop,
    /// Throw this episode away and record it again.
    Rerecord,
    /// Throw this episode away and record no more.
    Discard,
}

impl Command {
    /// From a `RecorderControl` command code (`None` for setting the task, or an unknown code).
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            recorder_command::NEXT => Some(Self::Next),
            recorder_command::STOP => Some(Self::Stop),
            recorder_command::RERECORD => Some(Self::Rerecord),
            recorder_command::DISCARD => Some(Self::Discard),
            _ => None,
        }
    }
}

/// What happened since the last tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct Inputs {
    pub command: Option<Command>,
    /// A sim episode this recorder has not recorded is under way.
    pub sim_episode_began: bool,
    /// The episode's data has reached its end: the sim's episode is over,
    /// or (wall clock) a frame came past `episode_s`.
    pub episode_over: bool,
    /// The episode in hand has no frame yet.
    pub episode_empty: bool,
    /// A camera stopped delivering during the episode in hand (some rows
    /// carry a stale frame of it).
    pub camera_lost: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    Resetting { until_ns: u64 },
    Recording { since_ns: u64 },
    Done,
}

/// Why an episode is thrown away.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiscardReason {
    /// The operator said so (rerecord, discard).
    Asked,
    /// It ended before its first frame.
    Empty,
    /// The run stopped less than a second into it.
    TooShort,
    /// A camera stopped delivering during it, and the setup discards such episodes.
    CameraLost,
}

/// What to do now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    Wait,
    /// Begin a new episode.
    Begin,
    /// Finish the episode in hand and save it (in the background; then [`EpisodePhases::saved`]).
    Save,
    Discard(DiscardReason),
    /// No more episodes: the recording is over once the saves are.
    Finish,
}

/// The phase with the counts it depends on.
#[derive(Debug, Clone)]
pub struct EpisodePhases {
    plan: EpisodePlan,
    phase: Phase,
    /// Episodes this run saved, and saves still under way.
    saved: u32,
    saving: u32,
    /// Stop or discard was asked for: done after this episode.
    stop_after: bool,
}

impl EpisodePhases {
    /// `saved`: episodes the run saved before this recorder started (a
    /// restarted one); the first episode begins at once.
    pub fn new(plan: EpisodePlan, saved: u32, now_ns: u64) -> Self {
        Self { plan, phase: Phase::Resetting { until_ns: now_ns }, saved, saving: 0, stop_after: false }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn saved_count(&self) -> u32 {
        self.saved
    }

    /// A background save finished.
    pub fn saved(&mut self) {
        self.saving = self.saving.saturating_sub(1);
        self.saved += 1;
    }

    /// Done, and every save finished.
    pub fn finished(&self) -> bool {
        self.phase == Phase::Done && self.saving == 0
    }

    pub fn tick(&mut self, now_ns: u64, inputs: &Inputs) -> Step {
        match self.phase {
            Phase::Done => Step::Wait,
            Phase::Resetting { until_ns } => self.resetting(now_ns, until_ns, inputs),
            Phase::Recording { since_ns } => self.recording(now_ns, since_ns, inputs),
        }
    }

    fn resetting(&mut self, now_ns: u64, until_ns: u64, inputs: &Inputs) -> Step {
        let started = self.saved + self.saving;
        let enough = self.plan.episodes.is_some_and(|n| started >= n);
        self.stop_after |= matches!(inputs.command, Some(Command::Stop | Command::Discard));
        if self.stop_after || enough {
            self.phase = Phase::Done;
            return Step::Finish;
        }
        let begin = match self.plan.sim {
            true => inputs.sim_episode_began,
            false => now_ns >= until_ns || inputs.command == Some(Command::Next),
        };
        if !begin {
            return Step::Wait;
        }
        self.phase = Phase::Recording { since_ns: now_ns };
        Step::Begin
    }

    fn recording(&mut self, now_ns: u64, since_ns: u64, inputs: &Inputs) -> Step {
        // Without frames (a stalled camera) the wall clock ends it; a
        // simulated episode ends with the sim's.
        let timed_out = !self.plan.sim && now_ns.saturating_sub(since_ns) as f64 >= (self.plan.episode_s + 0.5) * 1e9;
        let ending = inputs.episode_over || timed_out || matches!(inputs.command, Some(Command::Next | Command::Stop));
        let discarding = !ending && matches!(inputs.command, Some(Command::Rerecord | Command::Discard));
        if !(ending || discarding) {
            return Step::Wait;
        }
        self.stop_after |= inputs.command == Some(if discarding { Command::Discard } else { Command::Stop });
        self.phase = Phase::Resetting { until_ns: now_ns + (self.plan.reset_s * 1e9) as u64 };
        if discarding {
            Step::Discard(DiscardReason::Asked)
        } else if inputs.episode_empty {
            Step::Discard(DiscardReason::Empty)
        } else if inputs.camera_lost && self.plan.discard_camera_loss {
            Step::Discard(DiscardReason::CameraLost)
        } else {
            self.saving += 1;
            Step::Save
        }
    }

    /// The run is stopping: what to do with the episode in hand, recorded
    /// for `recorded_s` (kept if it has a second of data).
    pub fn stop(&mut self, recorded_s: f64) -> Option<Step> {
        let recording = matches!(self.phase, Phase::Recording { .. });
        self.phase = Phase::Done;
        match (recording, recorded_s >= 1.0) {
            (false, _) => None,
            (true, true) => {
                self.saving += 1;
                Some(Step::Save)
            }
            (true, false) => Some(Step::Discard(DiscardReason::TooShort)),
        }
    }

    /// The status's state (`recorder_state`) and the seconds left in this phase.
    pub fn status(&self, now_ns: u64) -> (u32, f64) {
        use crate::msg::recorder_state;
        let left = |end_ns: u64| end_ns.saturating_sub(now_ns) as f64 / 1e9;
        match self.phase {
            Phase::Recording { since_ns } => {
                (recorder_state::RECORDING, self.plan.episode_s - now_ns.saturating_sub(since_ns) as f64 / 1e9)
            }
            Phase::Resetting { until_ns } => (recorder_state::RESETTING, left(until_ns)),
            // Still saving: shown as the reset it is.
            Phase::Done if self.saving > 0 => (recorder_state::RESETTING, 0.0),
            Phase::Done => (recorder_state::DONE, 0.0),
        }
    }
}

#[cfg(test)]
#[path = "episode_phases_tests.rs"]
mod tests;
