//! Episodes of a simulated task: the console announces each one (index and
//! seed) to the sim, watches the sim's status, and counts successes.

use foresight_drivers::sim::EPISODE_STEPS;
use foresight_runtime::bus::{topic, Bus, Publisher, Subscriber};
use foresight_runtime::clock::now_ns;
use foresight_runtime::msg::{Episode, SimStatus};
use foresight_runtime::setup::SimSpec;
use serde::Serialize;

/// One played episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub index: u32,
    pub seed: u32,
    pub max_reward: u32,
    pub success: bool,
    /// Wall time from the episode's announcement to its last step.
    pub seconds: f64,
    /// Commanded control steps, and the simulated time they make.
    pub steps: u32,
    pub sim_s: f64,
    pub realtime_factor: f32,
}

/// The report's `task` section.
#[derive(Debug, Clone, Serialize)]
pub struct TaskReport {
    pub name: String,
    pub episodes: u32,
    pub successes: u32,
    pub success_rate: f64,
    pub results: Vec<EpisodeResult>,
}

pub struct Episodes {
    task: String,
    first_seed: u32,
    period_s: f64,
    /// Stop after this many; None plays until the run ends.
    total: Option<u32>,
    out: Publisher<Episode>,
    status: Subscriber<SimStatus>,
    current: Option<(Episode, u64)>,
    last_status: Option<SimStatus>,
    results: Vec<EpisodeResult>,
}

impl Episodes {
    pub fn new(bus: &Bus, sim: &SimSpec, control_hz: f64, total: Option<u32>) -> anyhow::Result<Self> {
        Ok(Self {
            task: sim.task.as_str().to_string(),
            first_seed: sim.seed,
            period_s: 1.0 / control_hz,
            total,
            out: bus.publisher(topic::SIM_EPISODE)?,
            status: bus.subscriber(topic::SIM_STATUS)?,
            current: None,
            last_status: None,
            results: Vec::new(),
        })
    }

    fn announce(&mut self, index: u32) -> anyhow::Result<()> {
        let e = Episode { header: Default::default(), index, seed: self.first_seed.wrapping_add(index) };
        self.out.publish(e)?;
        self.current = Some((e, now_ns()));
        Ok(())
    }

    /// Reads the sim's status; starts the next episode when one ends.
    /// Returns a finished episode, if any, and whether all are done.
    pub fn poll(&mut self) -> anyhow::Result<(Option<EpisodeResult>, bool)> {
        // A (re)started sim gets the current episode from the history.
        self.out.update_connections()?;
        if self.current.is_none() {
            if self.total == Some(0) {
                return Ok((None, true));
            }
            self.announce(0)?;
        }
        let mut finished = None;
        while let Some(s) = self.status.try_recv()? {
            self.last_status = Some(s);
            let (e, started) = self.current.expect("announced above");
            let recorded = self.results.last().is_some_and(|r| r.index == e.index);
            if s.episode != e.index || (s.step as usize) < EPISODE_STEPS + 1 || recorded {
                continue;
            }
            let r = EpisodeResult {
                index: e.index,
                seed: e.seed,
                max_reward: s.max_reward,
                success: s.success != 0,
                seconds: (now_ns() - started) as f64 / 1e9,
                steps: s.step,
                sim_s: s.step as f64 * self.period_s,
                realtime_factor: s.realtime_factor,
            };
            self.results.push(r.clone());
            finished = Some(r);
            if self.total.is_none_or(|t| e.index + 1 < t) {
                self.announce(e.index + 1)?;
            }
        }
        let done = self.total.is_some_and(|t| self.results.len() as u32 >= t);
        Ok((finished, done))
    }

    pub fn report(&self) -> TaskReport {
        let successes = self.results.iter().filter(|r| r.success).count() as u32;
        let episodes = self.results.len() as u32;
        TaskReport {
            name: self.task.clone(),
            episodes,
            successes,
            success_rate: if episodes > 0 { successes as f64 / episodes as f64 } else { 0.0 },
            results: self.results.clone(),
        }
    }
}
