//! How action chunks become one command per control step. Open loop is the
//! paper's way: run a chunk (or its first `n` actions), then ask for the
//! next. ACT's temporal ensembling asks at every step and averages every
//! chunk's action for that step, oldest first, with weights `exp(-k·i)`.
//!
//! Steps are control periods on whatever clock the node runs: commands sent
//! in a lockstep sim's episode, or periods of the wall clock.

use std::collections::VecDeque;

/// How chunks are executed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Execution {
    /// Each chunk's first `actions` (all when `None`), then the next chunk.
    OpenLoop { actions: Option<usize> },
    /// A chunk every step; the actions for a step averaged with weights
    /// `exp(-k·i)`, `i = 0` for the oldest chunk (ACT uses k = 0.01).
    TemporalEnsemble { k: f64 },
}

impl Execution {
    /// The report's and the log's words for it.
    pub fn describe(&self) -> String {
        match self {
            Execution::OpenLoop { actions: None } => "open loop, whole chunks".into(),
            Execution::OpenLoop { actions: Some(n) } => format!("open loop, {n} actions per chunk"),
            Execution::TemporalEnsemble { k } => format!("temporal ensembling, k = {k}"),
        }
    }
}

#[derive(Debug, Clone)]
struct Chunk {
    /// The step the chunk's observation was taken at: row `i` is for step `start + i`.
    start: u64,
    actions: Vec<Vec<f32>>,
}

impl Chunk {
    fn get(&self, step: u64) -> Option<&Vec<f32>> {
        step.checked_sub(self.start).and_then(|i| self.actions.get(i as usize))
    }
}

/// The chunks in play and which action each step gets.
#[derive(Debug, Clone)]
pub struct ActionSchedule {
    execution: Execution,
    /// Oldest first; open loop keeps only the newest.
    chunks: VecDeque<Chunk>,
}

impl ActionSchedule {
    pub fn new(execution: Execution) -> Self {
        Self { execution, chunks: VecDeque::new() }
    }

    pub fn execution(&self) -> Execution {
        self.execution
    }

    /// Forget every chunk (a new episode, or the followers were taken back).
    pub fn clear(&mut self) {
        self.chunks.clear();
    }

    pub fn is_empty(&self) -> bool {
        self.chunks.is_empty()
    }

    /// Actions left to execute from `step` on.
    pub fn remaining(&self, step: u64) -> usize {
        let Some(c) = self.chunks.back() else { return 0 };
        let end = c.start + self.limit(c) as u64;
        end.saturating_sub(step.max(c.start)) as usize
    }

    /// Whether to ask for a chunk at `step`, when an answer takes about
    /// `lead` steps to arrive (0 in lockstep, where time waits for it).
    pub fn wants_chunk(&self, step: u64, lead: usize) -> bool {
        match self.execution {
            Execution::OpenLoop { .. } => self.remaining(step) <= lead,
            Execution::TemporalEnsemble { .. } => self.chunks.back().is_none_or(|c| c.start < step),
        }
    }

    /// A chunk whose observation was taken at step `start`.
    pub fn push(&mut self, start: u64, actions: Vec<Vec<f32>>) {
        if matches!(self.execution, Execution::OpenLoop { .. }) {
            self.chunks.clear();
        }
        self.chunks.push_back(Chunk { start, actions });
    }

    /// The action for `step`, if a chunk covers it; chunks that end before
    /// `step` are dropped.
    pub fn action(&mut self, step: u64) -> Option<Vec<f32>> {
        while self.chunks.front().is_some_and(|c| c.start + c.actions.len() as u64 <= step) {
            self.chunks.pop_front();
        }
        match self.execution {
            Execution::OpenLoop { .. } => {
                let c = self.chunks.back()?;
                let i = step.checked_sub(c.start)? as usize;
                (i < self.limit(c)).then(|| c.actions[i].clone())
            }
            Execution::TemporalEnsemble { k } => {
                let mut sum: Option<Vec<f64>> = None;
                let mut total = 0.0;
                for (i, a) in self.chunks.iter().filter_map(|c| c.get(step)).enumerate() {
                    let w = (-k * i as f64).exp();
                    let acc = sum.get_or_insert_with(|| vec![0.0; a.len()]);
                    acc.iter_mut().zip(a).for_each(|(s, v)| *s += w * *v as f64);
                    total += w;
                }
                sum.map(|s| s.iter().map(|v| (v / total) as f32).collect())
            }
        }
    }

    fn limit(&self, c: &Chunk) -> usize {
        match self.execution {
            Execution::OpenLoop { actions: Some(n) } => n.min(c.actions.len()),
            _ => c.actions.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(first: f32, len: usize) -> Vec<Vec<f32>> {
        (0..len).map(|i| vec![first + i as f32, -(first + i as f32)]).collect()
    }

    #[test]
    fn open_loop_runs_the_whole_chunk_then_asks_again() {
        let mut s = ActionSchedule::new(Execution::OpenLoop { actions: None });
        assert!(s.wants_chunk(0, 0) && s.action(0).is_none());
        s.push(0, chunk(10.0, 4));
        for step in 0..4 {
            assert!(!s.wants_chunk(step, 0), "step {step}");
            assert_eq!(s.action(step), Some(vec![10.0 + step as f32, -10.0 - step as f32]));
        }
        assert!(s.wants_chunk(4, 0));
        assert_eq!(s.action(4), None, "ran out");
    }

    #[test]
    fn open_loop_with_a_limit_and_a_lead() {
        let mut s = ActionSchedule::new(Execution::OpenLoop { actions: Some(3) });
        s.push(5, chunk(0.0, 10));
        assert_eq!(s.remaining(5), 3);
        assert!(!s.wants_chunk(5, 2) && s.wants_chunk(6, 2), "asks two steps before the end");
        assert_eq!(s.action(7), Some(vec![2.0, -2.0]));
        assert_eq!(s.action(8), None, "only the first three");
        // A late chunk (observed at step 5, arriving at step 7) skips what is past.
        s.push(5, chunk(100.0, 10));
        assert_eq!(s.action(7), Some(vec![102.0, -102.0]));
        assert_eq!(s.action(4), None, "before the observation");
    }

    #[test]
    fn temporal_ensembling_weighs_the_oldest_chunk_most() {
        let k = 0.5;
        let mut s = ActionSchedule::new(Execution::TemporalEnsemble { k });
        s.push(0, chunk(0.0, 3)); // steps 0, 1, 2: 0, 1, 2
        assert!(s.wants_chunk(1, 0) && !s.wants_chunk(0, 0));
        s.push(1, chunk(10.0, 3)); // steps 1, 2, 3: 10, 11, 12
        s.push(2, chunk(20.0, 3)); // steps 2, 3, 4: 20, 21, 22
        let w = [1.0, (-k).exp(), (-2.0 * k).exp()];
        let want = (2.0 * w[0] + 11.0 * w[1] + 20.0 * w[2]) / (w[0] + w[1] + w[2]);
        let got = s.action(2).unwrap();
        assert!((got[0] as f64 - want).abs() < 1e-5, "{got:?} vs {want}");
        assert!((got[1] as f64 + want).abs() < 1e-5);
        // Step 3: the first chunk has ended; the second is now the oldest.
        let want = (12.0 + 21.0 * (-k).exp()) / (1.0 + (-k).exp());
        assert!((s.action(3).unwrap()[0] as f64 - want).abs() < 1e-5);
        assert_eq!(s.action(4), Some(vec![22.0, -22.0]));
        assert_eq!(s.action(5), None);
        assert!(s.is_empty(), "every chunk has ended");
    }

    #[test]
    fn clear_forgets_the_episode() {
        let mut s = ActionSchedule::new(Execution::OpenLoop { actions: None });
        s.push(0, chunk(0.0, 5));
        s.clear();
        assert_eq!(s.action(1), None);
        assert!(s.wants_chunk(0, 0));
    }
}
