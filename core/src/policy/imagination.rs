//! Imagination against reality. The policy's imagined future frames are
//! kept until the real frames of the same times arrive, then scored per
//! horizon step: imagined vs real, beside two baselines on the same frames,
//! the tokenizer's own reconstruction of the real future (the ceiling: what
//! a perfect prediction of the codes would give) and the observed frame held
//! still (the floor: predicting that nothing moves). Moving pixels are the
//! ones where the real frame differs from the observed one.
//!
//! Times are whatever clock the caller uses (a lockstep sim's steps × period,
//! or capture times); a real frame fills the first slot whose time it has
//! reached.

use std::collections::VecDeque;

use serde::Serialize;

use crate::tokenizer::metrics::FrameScore;
use foresight_runtime::msg::ImaginationScores;

/// An imagination waiting for its future.
#[derive(Debug, Clone)]
struct Pending {
    id: u64,
    observation: u64,
    period: u64,
    observed: Vec<u8>,
    imagined: Vec<Vec<u8>>,
    real: Vec<Option<Vec<u8>>>,
    missed: bool,
}

impl Pending {
    /// A real frame fills the first empty slot whose time it has reached.
    /// A frame a whole period past its slot's time means that time was
    /// never seen: the imagination cannot be scored.
    fn offer(&mut self, t: u64, frame: &[u8]) {
        if let Some(i) = self.real.iter().position(Option::is_none) {
            let at = self.observation + (i as u64 + 1) * self.period;
            if t >= at + self.period {
                self.missed = true;
            } else if t >= at && frame.len() == self.observed.len() {
                self.real[i] = Some(frame.to_vec());
            }
        }
    }
}

/// An imagination whose real future has arrived.
#[derive(Debug, Clone)]
pub struct Arrived {
    pub id: u64,
    /// The observation's time and the time between frames (caller's clock).
    pub observation: u64,
    pub period: u64,
    /// The frame the imagination started from.
    pub observed: Vec<u8>,
    pub imagined: Vec<Vec<u8>>,
    /// `real[i]` is the frame at `observation + (i + 1) · period`.
    pub real: Vec<Vec<u8>>,
}

/// Imaginations in flight, oldest first, and the recent real frames (an
/// imagination can arrive after part of its future has happened: the world
/// goes on while the policy imagines, unless a lockstep sim waits for it).
#[derive(Debug, Default)]
pub struct FutureWatch {
    pending: VecDeque<Pending>,
    next_id: u64,
    history: VecDeque<(u64, Vec<u8>)>,
    /// How far back the history reaches (the longest imagined horizon).
    keep: u64,
    missed: u64,
}

impl FutureWatch {
    /// Most imaginations waited for at once; older ones are given up.
    const MAX_PENDING: usize = 8;

    /// `keep`: how long real frames are kept for imaginations still to come.
    pub fn new(keep: u64) -> Self {
        Self { keep, ..Default::default() }
    }

    /// Starts waiting for the future of an imagination made at `observation`
    /// from the frame `observed`; returns its id and what the frames seen
    /// since then already complete (this one, if its whole future is past).
    pub fn imagined(
        &mut self,
        observation: u64,
        period: u64,
        observed: Vec<u8>,
        imagined: Vec<Vec<u8>>,
    ) -> (u64, Vec<Arrived>) {
        let id = self.next_id;
        self.next_id += 1;
        if imagined.is_empty() || period == 0 {
            return (id, Vec::new());
        }
        if self.pending.len() == Self::MAX_PENDING {
            self.pending.pop_front();
        }
        let real = vec![None; imagined.len()];
        let mut p = Pending { id, observation, period, observed, imagined, real, missed: false };
        for (t, f) in &self.history {
            p.offer(*t, f);
        }
        self.pending.push_back(p);
        (id, self.take_complete())
    }

    /// A real frame at time `t`; returns the imaginations it completes.
    pub fn frame(&mut self, t: u64, frame: &[u8]) -> Vec<Arrived> {
        for p in &mut self.pending {
            p.offer(t, frame);
        }
        self.history.push_back((t, frame.to_vec()));
        while self.history.front().is_some_and(|(old, _)| old + self.keep < t) {
            self.history.pop_front();
        }
        self.take_complete()
    }

    fn take_complete(&mut self) -> Vec<Arrived> {
        let before = self.pending.len();
        self.pending.retain(|p| !p.missed);
        self.missed += (before - self.pending.len()) as u64;
        let mut done = Vec::new();
        while let Some(i) = self.pending.iter().position(|p| p.real.iter().all(Option::is_some)) {
            let p = self.pending.remove(i).expect("found");
            done.push(Arrived {
                id: p.id,
                observation: p.observation,
                period: p.period,
                observed: p.observed,
                imagined: p.imagined,
                real: p.real.into_iter().map(|f| f.expect("complete")).collect(),
            });
        }
        done
    }

    /// Gives up every pending imagination (a new episode: their future will
    /// not happen); returns how many.
    pub fn clear(&mut self) -> usize {
        let n = self.pending.len();
        self.pending.clear();
        self.history.clear();
        n
    }

    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Imaginations given up because a frame time of theirs was never seen.
    pub fn missed(&self) -> u64 {
        self.missed
    }
}

/// One imagination's scores per horizon frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HorizonScores {
    pub imagined: Vec<FrameScore>,
    /// Absent without a reconstruction of the real frames.
    pub ceiling: Vec<FrameScore>,
    pub floor: Vec<FrameScore>,
}

impl HorizonScores {
    /// Scores `a`; `reconstructed[i]` is the tokenizer's reconstruction of `a.real[i]`.
    pub fn of(a: &Arrived, reconstructed: Option<&[Vec<u8>]>) -> Self {
        let score = |got: &[u8], want: &[u8]| {
            let mut s = FrameScore::default();
            s.add(got, want, &a.observed);
            s
        };
        Self {
            imagined: a.imagined.iter().zip(&a.real).map(|(g, w)| score(g, w)).collect(),
            ceiling: reconstructed
                .map(|r| r.iter().zip(&a.real).map(|(g, w)| score(g, w)).collect())
                .unwrap_or_default(),
            floor: a.real.iter().map(|w| score(&a.observed, w)).collect(),
        }
    }
}

/// Means over many imaginations, per horizon frame: the report's `imagination` section.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ImaginationReport {
    /// Imaginations scored, and those whose future never came (an episode ended first).
    pub scored: u64,
    pub unfinished: u64,
    pub horizon: Vec<HorizonMean>,
}

/// PSNR (dB) at one horizon frame, averaged over imaginations.
#[derive(Debug, Clone, Default, Serialize)]
pub struct HorizonMean {
    /// Frames ahead of the observation, and that in seconds where known.
    pub frame: usize,
    pub seconds_ahead: f64,
    pub count: u64,
    pub imagined_db: f64,
    pub ceiling_db: Option<f64>,
    pub floor_db: f64,
    /// On the moving pixels; over the imaginations where something moved.
    pub moving_count: u64,
    pub imagined_moving_db: Option<f64>,
    pub ceiling_moving_db: Option<f64>,
    pub floor_moving_db: Option<f64>,
}

/// Running sums behind an [`ImaginationReport`].
#[derive(Debug, Clone, Default)]
pub struct ImaginationTally {
    scored: u64,
    unfinished: u64,
    period_s: f64,
    /// Per horizon frame: [imagined, ceiling, floor] × [whole, moving] PSNR sums, counts.
    sums: Vec<Sums>,
}

#[derive(Debug, Clone, Default)]
struct Sums {
    n: u64,
    whole: [f64; 3],
    ceiling_n: u64,
    moving_n: u64,
    moving: [f64; 3],
    ceiling_moving_n: u64,
}

impl ImaginationTally {
    /// `period_s`: time between imagined frames.
    pub fn new(period_s: f64) -> Self {
        Self { period_s, ..Default::default() }
    }

    pub fn unfinished(&mut self, n: u64) {
        self.unfinished += n;
    }

    /// One scored imagination, as PSNR per horizon frame (see [`ImaginationScores`]).
    pub fn add(&mut self, s: &ImaginationScores) {
        self.scored += 1;
        if self.sums.len() < s.frames() {
            self.sums.resize(s.frames(), Sums::default());
        }
        for (i, sum) in self.sums.iter_mut().enumerate().take(s.frames()) {
            sum.n += 1;
            sum.whole[0] += s.imagined_db[i];
            sum.whole[2] += s.floor_db[i];
            if let Some(c) = s.ceiling_db.get(i) {
                sum.whole[1] += c;
                sum.ceiling_n += 1;
            }
            if let (Some(m), Some(f)) = (s.imagined_moving_db[i], s.floor_moving_db[i]) {
                sum.moving_n += 1;
                sum.moving[0] += m;
                sum.moving[2] += f;
                if let Some(Some(c)) = s.ceiling_moving_db.get(i) {
                    sum.moving[1] += c;
                    sum.ceiling_moving_n += 1;
                }
            }
        }
    }

    pub fn report(&self) -> ImaginationReport {
        let mean = |s: f64, n: u64| (n > 0).then(|| s / n as f64);
        ImaginationReport {
            scored: self.scored,
            unfinished: self.unfinished,
            horizon: self
                .sums
                .iter()
                .enumerate()
                .map(|(i, s)| HorizonMean {
                    frame: i + 1,
                    seconds_ahead: (i + 1) as f64 * self.period_s,
                    count: s.n,
                    imagined_db: mean(s.whole[0], s.n).unwrap_or(0.0),
                    ceiling_db: mean(s.whole[1], s.ceiling_n),
                    floor_db: mean(s.whole[2], s.n).unwrap_or(0.0),
                    moving_count: s.moving_n,
                    imagined_moving_db: mean(s.moving[0], s.moving_n),
                    ceiling_moving_db: mean(s.moving[1], s.ceiling_moving_n),
                    floor_moving_db: mean(s.moving[2], s.moving_n),
                })
                .collect(),
        }
    }
}

impl From<&HorizonScores> for ImaginationScores {
    fn from(h: &HorizonScores) -> Self {
        let whole = |v: &[FrameScore]| v.iter().map(FrameScore::psnr_db).collect();
        let moving = |v: &[FrameScore]| v.iter().map(FrameScore::moving_psnr_db).collect();
        Self {
            imagined_db: whole(&h.imagined),
            ceiling_db: whole(&h.ceiling),
            floor_db: whole(&h.floor),
            imagined_moving_db: moving(&h.imagined),
            ceiling_moving_db: moving(&h.ceiling),
            floor_moving_db: moving(&h.floor),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(v: u8) -> Vec<u8> {
        vec![v; 4 * 4 * 3]
    }

    #[test]
    fn real_frames_fill_the_imagined_times_in_order() {
        let mut w = FutureWatch::new(1000);
        let (id, done) = w.imagined(100, 10, frame(0), vec![frame(1), frame(2), frame(3)]);
        assert!(done.is_empty());
        assert!(w.frame(105, &frame(50)).is_empty(), "before the first imagined time");
        assert!(w.frame(110, &frame(10)).is_empty());
        assert!(w.frame(121, &frame(20)).is_empty(), "the first frame at or after 120");
        let done = w.frame(130, &frame(30));
        assert_eq!(done.len(), 1);
        assert_eq!(done[0].id, id);
        assert_eq!(done[0].real, vec![frame(10), frame(20), frame(30)]);
        assert_eq!(w.pending(), 0);
    }

    #[test]
    fn a_new_episode_gives_up_what_was_pending() {
        let mut w = FutureWatch::new(1000);
        w.imagined(0, 5, frame(0), vec![frame(1)]);
        w.imagined(3, 5, frame(0), vec![frame(1), frame(2)]);
        assert_eq!(w.clear(), 2);
        assert!(w.frame(100, &frame(9)).is_empty());
        // The last episode's frames are gone from the history too.
        assert!(w.imagined(50, 5, frame(0), vec![frame(1)]).1.is_empty());
    }

    #[test]
    fn an_imagination_that_arrives_late_finds_its_past_future_in_the_history() {
        let mut w = FutureWatch::new(30);
        for t in (0..=100).step_by(10) {
            assert!(w.frame(t, &frame(t as u8)).is_empty());
        }
        // Observed at 60, imagined 70 and 80: both already seen.
        let (_, done) = w.imagined(60, 10, frame(60), vec![frame(1), frame(2)]);
        assert_eq!(done.len(), 1);
        assert_eq!(done[0].real, vec![frame(70), frame(80)]);
        // Observed at 20: its frame at 30 has left the 30-long history, and
        // 70 is far too late to stand in for it.
        let (_, done) = w.imagined(20, 10, frame(20), vec![frame(1)]);
        assert!(done.is_empty());
        assert_eq!((w.missed(), w.pending()), (1, 0));
    }

    #[test]
    fn the_scores_place_an_imagination_between_floor_and_ceiling() {
        // The observed frame is dark; the real future brightens; the imagination
        // gets half-way, the reconstruction nearly all the way.
        let a = Arrived {
            id: 0,
            observation: 0,
            period: 1,
            observed: frame(0),
            imagined: vec![frame(50), frame(100)],
            real: vec![frame(100), frame(200)],
            // (moving: every pixel differs from the observed frame by > 32)
        };
        let recon = vec![frame(98), frame(197)];
        let h = HorizonScores::of(&a, Some(&recon));
        let s = ImaginationScores::from(&h);
        for i in 0..2 {
            assert!(s.floor_db[i] < s.imagined_db[i] && s.imagined_db[i] < s.ceiling_db[i], "{s:?}");
            assert_eq!(s.imagined_moving_db[i], Some(s.imagined_db[i]), "every pixel moved");
        }
        let mut t = ImaginationTally::new(0.1);
        t.add(&s);
        t.add(&s);
        t.unfinished(1);
        let r = t.report();
        assert_eq!((r.scored, r.unfinished, r.horizon.len()), (2, 1, 2));
        assert_eq!(r.horizon[1].count, 2);
        assert!((r.horizon[1].seconds_ahead - 0.2).abs() < 1e-12);
        assert!((r.horizon[0].imagined_db - s.imagined_db[0]).abs() < 1e-9);
        assert_eq!(r.horizon[0].ceiling_db, Some(s.ceiling_db[0]));
    }
}
