//! The scheduler in every mode and phase, on both clocks, without a bus or
//! an inference thread: what the policy node would ask and send.

use super::*;

const MS: u64 = 1_000_000;
/// 50 Hz.
const PERIOD: u64 = 20 * MS;

fn settings(lockstep: bool) -> SchedulerSettings {
    SchedulerSettings {
        lockstep,
        sim: lockstep,
        episode_steps: 400,
        control_hz: 50.0,
        chunk: 10,
        execution: Execution::OpenLoop { actions: None },
        imagine_hz: 0.0,
        prefetch_actions: None,
    }
}

/// Rows `first`, `first + 1`, … of one joint.
fn chunk(first: f32, len: usize) -> Vec<Vec<f32>> {
    (0..len).map(|i| vec![first + i as f32]).collect()
}

fn policy(settings: SchedulerSettings) -> ChunkScheduler {
    let mut s = ChunkScheduler::new(settings, 0);
    s.set_mode(Mode::Policy);
    s
}

#[test]
fn the_wall_clock_asks_ahead_of_the_chunks_end_and_skips_the_actions_it_is_late_for() {
    let mut s = policy(settings(false));
    assert_eq!(s.tick(0, false), Tick::default(), "nothing before an observation");
    let t = s.tick(0, true).ask.expect("a first chunk");
    assert_eq!(t, Ticket { step: 0, generation: 0, imagine: false, execute: true });
    assert_eq!(s.tick(5 * MS, true), Tick::default(), "one request in flight at a time");
    assert_eq!(s.answered(&t, Duration::from_millis(30), &chunk(0.0, 10)), Answered::Executed);
    assert_eq!(s.tick(10 * MS, true).command, Some(vec![0.0]));
    assert_eq!(s.tick(15 * MS, true).command, None, "one action per period");
    assert_eq!(s.tick(PERIOD, true).command, Some(vec![1.0]));
    // 30 ms answers at 20 ms periods: asked 4 steps before the end (1.5 × 30 ms, plus one).
    let mut asked = None;
    for step in 2..=6 {
        let tick = s.tick(step * PERIOD, true);
        assert_eq!(tick.command, Some(vec![step as f32]));
        if let Some(a) = tick.ask {
            asked.get_or_insert((step, a));
        }
    }
    let (at, next) = asked.expect("asked for the next chunk");
    assert_eq!((at, next.step), (6, 6));
    // It arrives a step later: its first action (for step 6) is already past.
    assert_eq!(s.tick(7 * PERIOD, true).command, Some(vec![7.0]));
    assert_eq!(s.answered(&next, Duration::from_millis(30), &chunk(100.0, 10)), Answered::Executed);
    assert_eq!(s.tick(8 * PERIOD, true).command, Some(vec![102.0]), "the new chunk's action for step 8");
    assert_eq!(s.ran_out(), 0);
}

#[test]
fn running_out_of_actions_is_counted_once_per_gap() {
    let mut s = policy(settings(false));
    let t = s.tick(0, true).ask.expect("asked");
    s.answered(&t, Duration::ZERO, &chunk(0.0, 3));
    for step in 0..3 {
        assert!(s.tick(step * PERIOD, false).command.is_some());
    }
    for step in 3..8 {
        assert_eq!(s.tick(step * PERIOD, false).command, None, "step {step}: no chunk covers it");
    }
    assert_eq!(s.ran_out(), 1);
}

#[test]
fn prefetch_actions_fixes_how_early_the_next_chunk_is_asked_for() {
    let mut s = policy(SchedulerSettings { prefetch_actions: Some(3), ..settings(false) });
    let t = s.tick(0, true).ask.expect("asked");
    s.answered(&t, Duration::from_millis(500), &chunk(0.0, 10));
    let first = (0..10).find(|&step| s.tick(step * PERIOD, true).ask.is_some());
    assert_eq!(first, Some(7), "3 actions before the end, whatever inference took");
}

#[test]
fn a_lockstep_sim_steps_only_on_its_answer_and_waits_for_each_chunk() {
    let mut s = policy(settings(true));
    assert_eq!(s.tick(0, true), Tick::default(), "nothing before the sim's first episode");
    assert_eq!(s.sim_status(u32::MAX, 0, 0), None, "the status before any episode");
    assert_eq!(s.sim_status(0, 7, 0), Some(NewEpisode { episode: 0, seed: 7 }));
    let t = s.tick(0, true).ask.expect("asked at the episode's start");
    assert_eq!(t.step, 0);
    // Inference takes ten (wall-clock) seconds: no step is taken meanwhile.
    assert_eq!(s.tick(10_000 * MS, true), Tick::default());
    s.answered(&t, Duration::from_secs(10), &chunk(0.0, 10));
    for step in 0..10u32 {
        assert_eq!(s.tick(0, true).command, Some(vec![step as f32]));
        assert_eq!(s.tick(0, true), Tick::default(), "step {step}: the sim has not answered");
        assert_eq!(s.sim_status(0, 7, step + 1), None);
    }
    let tick = s.tick(0, true);
    assert_eq!((tick.ask.map(|a| a.step), tick.command), (Some(10), None), "the chunk ran out: ask, and wait");
    assert_eq!(s.ran_out(), 0, "in lockstep the sim waits: nothing ran out");
    assert_eq!(s.sim_step(), 10);
}

#[test]
fn a_lockstep_status_seen_twice_answers_one_command_only() {
    let mut s = policy(settings(true));
    s.sim_status(0, 7, 0);
    let t = s.tick(0, true).ask.unwrap();
    s.answered(&t, Duration::ZERO, &chunk(0.0, 10));
    assert_eq!(s.tick(0, true).command, Some(vec![0.0]));
    // The bridge sends the step-0 status again: the sim has not stepped.
    s.sim_status(0, 7, 0);
    assert_eq!(s.tick(0, true), Tick::default(), "a repeated status is no answer");
    s.sim_status(0, 7, 1);
    assert_eq!(s.tick(0, true).command, Some(vec![1.0]));
    s.sim_status(0, 7, 1);
    assert_eq!(s.tick(0, true), Tick::default());
}

#[test]
fn a_lockstep_policy_resumed_after_a_hold_commands_at_the_step_the_sim_waits_at() {
    let mut s = policy(settings(true));
    s.sim_status(0, 7, 0);
    let t = s.tick(0, true).ask.unwrap();
    s.answered(&t, Duration::ZERO, &chunk(0.0, 10));
    assert_eq!(s.tick(0, true).command, Some(vec![0.0]));
    // The link drops: the hold's own command steps the sim, and its status
    // overtakes the hold on the way to a remote policy, which answers it
    // with a command the workstation drops (it is in hold by then).
    s.sim_status(0, 7, 1);
    assert_eq!(s.tick(0, true).command, Some(vec![1.0]));
    s.set_mode(Mode::Hold);
    // Idle steps in hold do not count: the same step, again and again.
    for _ in 0..3 {
        s.sim_status(0, 7, 1);
        assert_eq!(s.tick(0, true).command, None);
    }
    // The operator resumes: the sim waits at step 1, so the policy asks and commands there.
    s.set_mode(Mode::Policy);
    let t = s.tick(0, true).ask.expect("asked at once");
    assert_eq!(t.step, 2, "the policy's own step count goes on");
    s.answered(&t, Duration::ZERO, &chunk(20.0, 10));
    assert_eq!(s.tick(0, true).command, Some(vec![20.0]));
    assert_eq!(s.tick(0, true), Tick::default(), "then one command per new step again");
    s.sim_status(0, 7, 2);
    assert_eq!(s.tick(0, true).command, Some(vec![21.0]));
}

#[test]
fn a_new_episode_drops_the_last_ones_chunk_and_its_answers_in_flight() {
    let mut s = policy(settings(true));
    s.sim_status(0, 1, 0);
    let t = s.tick(0, true).ask.expect("asked");
    s.answered(&t, Duration::ZERO, &chunk(0.0, 10));
    assert!(s.tick(0, true).command.is_some());
    s.sim_status(0, 1, 1);
    let late = s.tick(0, true);
    assert!(late.command.is_some() && late.ask.is_none());
    // The sim resets: the rest of the chunk is not executed.
    assert_eq!(s.sim_status(1, 2, 0), Some(NewEpisode { episode: 1, seed: 2 }));
    let fresh = s.tick(0, true);
    let t1 = fresh.ask.expect("asked afresh");
    assert_eq!((t1.step, t1.generation, fresh.command), (0, t.generation + 1, None));
    // An answer to a request of the last episode is dropped.
    let old = Ticket { generation: t.generation, ..t1 };
    assert_eq!(s.answered(&old, Duration::ZERO, &chunk(50.0, 10)), Answered::Stale);
    assert_eq!(s.tick(0, true).command, None);
    assert_eq!(s.answered(&t1, Duration::ZERO, &chunk(10.0, 10)), Answered::Executed);
    assert_eq!(s.tick(0, true).command, Some(vec![10.0]));
}

#[test]
fn after_an_episodes_last_step_nothing_is_asked_or_sent_until_the_next() {
    let mut s = policy(settings(true));
    s.sim_status(0, 1, 0);
    let t = s.tick(0, true).ask.expect("asked");
    s.answered(&t, Duration::ZERO, &chunk(0.0, 10));
    s.sim_status(0, 1, 401);
    assert_eq!(s.tick(0, true), Tick::default());
    s.sim_status(1, 2, 0);
    assert!(s.tick(0, true).ask.is_some());
}

#[test]
fn leaving_policy_mode_forgets_the_chunk_and_answers_then_are_only_shown() {
    let mut s = policy(settings(false));
    let t = s.tick(0, true).ask.expect("asked");
    s.answered(&t, Duration::ZERO, &chunk(0.0, 10));
    assert!(s.tick(0, true).command.is_some());
    for mode in [Mode::Teleop, Mode::Hold, Mode::EStop] {
        s.set_mode(mode);
        assert_eq!(s.tick(PERIOD, true), Tick::default(), "{mode:?}: no command, no chunk asked for");
    }
    s.set_mode(Mode::Policy);
    let tick = s.tick(2 * PERIOD, true);
    assert_eq!(tick.command, None, "the old chunk is gone");
    let t = tick.ask.expect("a fresh chunk");
    // The operator takes the followers back while it is inferred.
    s.set_mode(Mode::Teleop);
    assert_eq!(s.answered(&t, Duration::ZERO, &chunk(0.0, 10)), Answered::Shown);
    s.set_mode(Mode::Policy);
    assert_eq!(s.tick(3 * PERIOD, true).command, None, "a shown chunk is never executed later");
    assert_eq!(s.ran_out(), 0, "taken back is not running out");
}

#[test]
fn teleop_imagines_at_its_rate_and_executes_nothing() {
    let mut s = ChunkScheduler::new(SchedulerSettings { imagine_hz: 2.0, ..settings(false) }, 0);
    s.set_mode(Mode::Teleop);
    let t = s.tick(0, true).ask.expect("an imagination");
    assert!(t.imagine && !t.execute);
    assert_eq!(s.answered(&t, Duration::from_millis(100), &chunk(0.0, 10)), Answered::Shown);
    assert_eq!(s.tick(499 * MS, true), Tick::default(), "2 Hz");
    let t = s.tick(500 * MS, true).ask.expect("the next imagination");
    assert!(t.imagine && !t.execute);
}

#[test]
fn lockstep_policy_imagines_every_so_many_simulated_steps() {
    // 10 Hz at 50 Hz: every 5 steps; chunks of 4.
    let mut s = policy(SchedulerSettings { imagine_hz: 10.0, chunk: 4, ..settings(true) });
    s.sim_status(0, 1, 0);
    let mut imagined_at = Vec::new();
    for step in 0..16u32 {
        let tick = s.tick(0, true);
        if let Some(t) = tick.ask {
            assert!(t.execute);
            if t.imagine {
                imagined_at.push(t.step);
            }
            s.answered(&t, Duration::ZERO, &chunk(0.0, 4));
            assert!(s.tick(0, true).command.is_some());
        } else {
            assert!(tick.command.is_some());
        }
        s.sim_status(0, 1, step + 1);
    }
    assert_eq!(imagined_at, vec![0, 8], "chunks at 0, 4, 8, 12: imagined where 5 steps have passed");
}

#[test]
fn an_imagination_shown_before_policy_mode_leaves_the_lockstep_schedule_as_it_was() {
    let mut s = ChunkScheduler::new(SchedulerSettings { imagine_hz: 10.0, ..settings(true) }, 0);
    s.sim_status(0, 1, 0);
    // Held at the episode's start: the node imagines for the window.
    let shown = s.tick(0, true).ask.expect("an imagination to show");
    assert!(shown.imagine && !shown.execute);
    assert_eq!(s.answered(&shown, Duration::ZERO, &chunk(0.0, 10)), Answered::Shown);
    s.set_mode(Mode::Policy);
    let first = s.tick(0, true).ask.expect("the first executed chunk");
    assert!(first.execute && first.imagine, "imagined as if nothing was shown before: {first:?}");
}

#[test]
fn on_the_wall_clock_a_chunk_is_imagined_only_if_it_can_be_asked_for_in_time() {
    let mut s = policy(SchedulerSettings { imagine_hz: 100.0, ..settings(false) });
    let t = s.tick(0, true).ask.expect("asked");
    assert!(t.imagine, "no inference time known yet");
    // Imagining takes 400 ms: 31 steps ahead, more than a 10-step chunk.
    s.answered(&t, Duration::from_millis(400), &chunk(0.0, 10));
    let next = (0..10).find_map(|step| s.tick(step * PERIOD, true).ask).expect("asked");
    assert!(!next.imagine && next.execute, "{next:?}");
    assert_eq!(next.step, 9, "a prediction (0 ms so far) is asked for one step ahead");
}

#[test]
fn lockstep_temporal_ensembling_asks_every_step_and_averages_the_chunks() {
    let k = 0.01;
    let mut s = policy(SchedulerSettings { execution: Execution::TemporalEnsemble { k }, ..settings(true) });
    s.sim_status(0, 1, 0);
    let t0 = s.tick(0, true).ask.expect("asked");
    s.answered(&t0, Duration::ZERO, &chunk(0.0, 10));
    assert_eq!(s.tick(0, true).command, Some(vec![0.0]));
    s.sim_status(0, 1, 1);
    let tick = s.tick(0, true);
    let t1 = tick.ask.expect("a chunk every step");
    assert_eq!((t1.step, tick.command), (1, None), "step 1 waits for its own chunk");
    s.answered(&t1, Duration::ZERO, &chunk(100.0, 10));
    let got = s.tick(0, true).command.expect("sent")[0] as f64;
    // Oldest first with weight 1, then e^-k: chunk 0's row 1 (1.0) and chunk 1's row 0 (100.0).
    let w = (-k).exp();
    assert!((got - (1.0 + w * 100.0) / (1.0 + w)).abs() < 1e-4, "{got}");
}

#[test]
fn lead_steps_is_one_and_a_half_inference_times_and_stays_inside_the_chunk() {
    assert_eq!(lead_steps(Duration::ZERO, PERIOD, 100), 1);
    assert_eq!(lead_steps(Duration::from_millis(30), PERIOD, 100), 4);
    assert_eq!(lead_steps(Duration::from_secs(10), PERIOD, 100), 99);
    assert_eq!(lead_steps(Duration::from_secs(10), PERIOD, 1), 1);
}
