//! The policy node's decisions, apart from its bus and its inference
//! thread: when to ask for a chunk and whether to imagine it, which action
//! each control step sends, and what a new sim episode or a change of mode
//! throws away. The node feeds it what arrived ([`ChunkScheduler::set_mode`],
//! [`ChunkScheduler::sim_status`], [`ChunkScheduler::answered`]) and asks it
//! what to do now ([`ChunkScheduler::tick`]).
//!
//! Two clocks. On the wall clock a step is a control period, and the next
//! chunk is asked for early enough to arrive before the current one runs
//! out. Against a lockstep sim a step is one command, taken only once the
//! sim has answered the last, so the sim waits while the policy infers.

use std::time::Duration;

use crate::execution::{ActionSchedule, Execution};
use crate::msg::Mode;

/// What the scheduler is told once, at the start.
#[derive(Debug, Clone)]
pub struct SchedulerSettings {
    /// A lockstep sim: simulated time waits for the policy.
    pub lockstep: bool,
    /// A sim publishes its episodes: nothing is asked before the first.
    pub sim: bool,
    /// A sim episode's steps; after the last, nothing until the next episode.
    pub episode_steps: usize,
    pub control_hz: f64,
    /// The policy's chunk length.
    pub chunk: usize,
    pub execution: Execution,
    /// Imaginations per second (0: never imagine).
    pub imagine_hz: f64,
    /// Wall clock: ask this many steps before a chunk ends, instead of
    /// what the last inference times say.
    pub prefetch_actions: Option<usize>,
}

impl SchedulerSettings {
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.control_hz) as u64
    }
}

/// What a request for a chunk is, carried unchanged into its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ticket {
    /// The step the observation was taken at: the chunk's first action is for it.
    pub step: u64,
    /// The episode (or mode spell) the request belongs to; an answer of an earlier one is dropped.
    pub generation: u64,
    /// Denoise the video queries too, and decode the imagined frames.
    pub imagine: bool,
    /// The followers run this chunk; otherwise it is only shown.
    pub execute: bool,
}

/// What to do at this tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tick {
    /// Observe now and ask the inference thread for a chunk.
    pub ask: Option<Ticket>,
    /// The joint targets to send to the followers, in their order.
    pub command: Option<Vec<f32>>,
}

/// A sim status's news.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NewEpisode {
    pub episode: u32,
    /// The episode's seed, for the policy's noise: in lockstep an
    /// evaluation then replays exactly.
    pub seed: u32,
}

/// What became of an answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Answered {
    /// Asked for in an earlier episode: dropped.
    Stale,
    /// Shown, not executed (teleop, or the mode changed while it was inferred).
    Shown,
    /// The followers run it from its observation's step.
    Executed,
}

/// How many steps ahead of a chunk's end to ask for the next, when an answer takes `took`.
pub fn lead_steps(took: Duration, period_ns: u64, chunk: usize) -> usize {
    let need = (took.as_nanos() as f64 * 1.5 / period_ns as f64).ceil() as usize + 1;
    need.clamp(1, chunk.saturating_sub(1).max(1))
}

#[derive(Debug)]
pub struct ChunkScheduler {
    settings: SchedulerSettings,
    period_ns: u64,
    schedule: ActionSchedule,
    mode: Mode,
    /// The sim episode being played, and whether its last step is taken.
    episode: Option<u32>,
    episode_over: bool,
    generation: u64,
    /// The sim's step count in this episode (lockstep: the clock frames are matched on).
    sim_step: u64,
    /// Lockstep: commands sent in this episode, and whether the sim has
    /// stepped (or reset) since the last.
    sent: u64,
    sim_answered: bool,
    /// Wall clock: where steps count from, and the last step an action was sent for.
    origin_ns: u64,
    last_sent: Option<u64>,
    in_flight: bool,
    /// When the last imagination was asked for: wall time (outside a
    /// lockstep policy), and step (in it).
    last_imagine_ns: Option<u64>,
    last_imagine_step: Option<u64>,
    /// Latest inference times, for how early to ask.
    predict_took: Duration,
    imagine_took: Option<Duration>,
    /// Actions were being sent, and how often they then ran out.
    running: bool,
    ran_out: u64,
}

impl ChunkScheduler {
    /// `origin_ns`: where the wall clock's steps count from.
    pub fn new(settings: SchedulerSettings, origin_ns: u64) -> Self {
        Self {
            period_ns: settings.period_ns(),
            schedule: ActionSchedule::new(settings.execution),
            settings,
            mode: Mode::Hold,
            episode: None,
            episode_over: false,
            generation: 0,
            sim_step: 0,
            sent: 0,
            sim_answered: false,
            origin_ns,
            last_sent: None,
            in_flight: false,
            last_imagine_ns: None,
            last_imagine_step: None,
            predict_took: Duration::ZERO,
            imagine_took: None,
            running: false,
            ran_out: 0,
        }
    }

    pub fn execution(&self) -> Execution {
        self.schedule.execution()
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The sim's step in this episode.
    pub fn sim_step(&self) -> u64 {
        self.sim_step
    }

    /// Times the followers ran out of actions (they held until the next chunk).
    pub fn ran_out(&self) -> u64 {
        self.ran_out
    }

    /// A mode command. Leaving policy mode forgets the chunks: taken back
    /// by the operator, the followers never resume an old chunk.
    pub fn set_mode(&mut self, mode: Mode) {
        if mode != Mode::Policy && self.mode == Mode::Policy {
            self.schedule.clear();
            self.running = false;
        }
        // A lockstep sim entering policy mode waits for a command at the
        // step it is at, whatever became of the commands before: one may
        // have been lost with a link, or answered by a hold's step, or sent
        // on a status that overtook the hold and dropped as outside policy
        // mode. Waiting for a new step then would wait for ever.
        if mode == Mode::Policy && self.mode != Mode::Policy && self.episode.is_some() {
            self.sim_answered = true;
        }
        self.mode = mode;
    }

    /// A sim status (read before the step's states: the sim publishes those
    /// first). A new episode starts the policy afresh: nothing of the last
    /// one is executed, and answers still on their way are dropped.
    pub fn sim_status(&mut self, episode: u32, seed: u32, step: u32) -> Option<NewEpisode> {
        if episode == u32::MAX {
            return None;
        }
        let new = self.episode != Some(episode);
        if new {
            self.episode = Some(episode);
            self.generation += 1;
            self.schedule.clear();
            (self.sent, self.last_imagine_step, self.running) = (0, None, false);
        }
        // The same step again (a bridge resends the last status to a peer
        // that may have missed it; an idle step before policy mode) answers
        // no command: only a new step does.
        self.sim_answered |= new || u64::from(step) != self.sim_step;
        self.sim_step = u64::from(step);
        self.episode_over = step as usize > self.settings.episode_steps;
        new.then_some(NewEpisode { episode, seed })
    }

    /// An answer to `ticket`, inferred in `took`.
    pub fn answered(&mut self, ticket: &Ticket, took: Duration, actions: &[Vec<f32>]) -> Answered {
        self.in_flight = false;
        if ticket.generation != self.generation {
            return Answered::Stale;
        }
        match ticket.imagine {
            true => self.imagine_took = Some(took),
            false => self.predict_took = took,
        }
        if ticket.execute && self.mode == Mode::Policy {
            self.schedule.push(ticket.step, actions.to_vec());
            Answered::Executed
        } else {
            Answered::Shown
        }
    }

    /// What to do at `now_ns` (wall clock); `observed`: every camera has a
    /// frame and every follower a state.
    pub fn tick(&mut self, now_ns: u64, observed: bool) -> Tick {
        let step = self.step(now_ns);
        let ask = match self.ready(observed) && !self.in_flight {
            true => self.ask(now_ns, step),
            false => None,
        };
        if ask.is_some() {
            self.in_flight = true;
        }
        Tick { ask, command: self.command(now_ns, step) }
    }

    fn step(&self, now_ns: u64) -> u64 {
        match self.settings.lockstep {
            true => self.sent,
            false => now_ns.saturating_sub(self.origin_ns) / self.period_ns,
        }
    }

    fn ready(&self, observed: bool) -> bool {
        observed
            && (!self.settings.sim || self.episode.is_some())
            && !self.episode_over
            // In lockstep an observation is the sim's answer to the last command.
            && (!self.settings.lockstep || self.sim_answered)
    }

    /// Steps ahead of a chunk's end to ask, for an answer that takes `took`.
    fn lead(&self, took: Duration) -> usize {
        match (self.settings.lockstep, self.settings.prefetch_actions) {
            (true, _) => 0,
            (false, Some(n)) => n,
            (false, None) => lead_steps(took, self.period_ns, self.settings.chunk),
        }
    }

    fn ask(&mut self, now_ns: u64, step: u64) -> Option<Ticket> {
        let s = &self.settings;
        let policy = self.mode == Mode::Policy;
        let imagination_due = s.imagine_hz > 0.0
            && match s.lockstep && policy {
                // Simulated time: every so many steps.
                true => {
                    let every = (s.control_hz / s.imagine_hz).round().max(1.0) as u64;
                    self.last_imagine_step.is_none_or(|last| step >= last + every)
                }
                false => {
                    self.last_imagine_ns.is_none_or(|last| now_ns.saturating_sub(last) as f64 >= 1e9 / s.imagine_hz)
                }
            };
        let (execute, imagine) = match policy {
            true => {
                // A chunk is imagined only when it can be asked for early enough.
                let imagine_est = self.imagine_took.unwrap_or(self.predict_took * 3);
                let imagine = imagination_due && (s.lockstep || self.lead(imagine_est) < s.chunk.saturating_sub(1));
                let took = if imagine { imagine_est } else { self.predict_took };
                let execute = self.schedule.wants_chunk(step, self.lead(took));
                (execute, imagine && execute)
            }
            false => (false, imagination_due),
        };
        if !(execute || imagine) {
            return None;
        }
        // Each clock keeps its own last imagination: one shown before policy
        // mode began must not shift a lockstep policy's imagination steps.
        match (imagine, s.lockstep && policy) {
            (true, true) => self.last_imagine_step = Some(step),
            (true, false) => self.last_imagine_ns = Some(now_ns),
            (false, _) => {}
        }
        Some(Ticket { step, generation: self.generation, imagine, execute })
    }

    fn command(&mut self, now_ns: u64, step: u64) -> Option<Vec<f32>> {
        let due = match self.settings.lockstep {
            true => self.sim_answered,
            false => self.last_sent != Some(step),
        };
        // In lockstep a step waits for the chunk asked for at it (temporal ensembling).
        let waiting = self.settings.lockstep && self.schedule.wants_chunk(step, 0);
        if self.mode != Mode::Policy || !due || waiting || self.episode_over {
            return None;
        }
        match self.schedule.action(step) {
            Some(action) => {
                self.last_sent = Some(self.step(now_ns));
                if self.settings.lockstep {
                    self.sent += 1;
                    self.sim_answered = false;
                }
                self.running = true;
                Some(action)
            }
            // The arm nodes' watchdogs hold the followers until the next
            // chunk (a lockstep sim simply waits for it).
            None => {
                if std::mem::take(&mut self.running) {
                    self.ran_out += 1;
                }
                None
            }
        }
    }
}

#[cfg(test)]
#[path = "chunk_scheduler_tests.rs"]
mod tests;
