//! Every command in every phase, on the wall clock and against a sim.

use super::*;
use crate::msg::recorder_state;

const S: u64 = 1_000_000_000;

fn wall() -> EpisodePlan {
    EpisodePlan { episode_s: 10.0, reset_s: 3.0, episodes: None, sim: false, discard_camera_loss: false }
}

fn with(command: Command) -> Inputs {
    Inputs { command: Some(command), ..Inputs::default() }
}

fn over() -> Inputs {
    Inputs { episode_over: true, ..Inputs::default() }
}

/// Recording since 0.
fn recording(plan: EpisodePlan) -> EpisodePhases {
    let mut p = EpisodePhases::new(plan, 0, 0);
    let began = match p.plan.sim {
        true => Inputs { sim_episode_began: true, ..Inputs::default() },
        false => Inputs::default(),
    };
    assert_eq!(p.tick(0, &began), Step::Begin);
    p
}

#[test]
fn the_first_episode_begins_at_once_and_a_reset_follows_each() {
    let mut p = recording(wall());
    assert_eq!(p.tick(S, &Inputs::default()), Step::Wait);
    assert_eq!(p.tick(2 * S, &over()), Step::Save);
    assert_eq!(p.phase(), Phase::Resetting { until_ns: 5 * S });
    assert_eq!(p.tick(4 * S, &Inputs::default()), Step::Wait);
    assert_eq!(p.tick(5 * S, &Inputs::default()), Step::Begin);
    assert_eq!(p.phase(), Phase::Recording { since_ns: 5 * S });
}

#[test]
fn next_keeps_the_episode_and_during_the_reset_starts_the_next_now() {
    let mut p = recording(wall());
    assert_eq!(p.tick(S, &with(Command::Next)), Step::Save);
    assert_eq!(p.tick(S + 1, &with(Command::Next)), Step::Begin, "the reset cut short");
}

#[test]
fn stop_keeps_the_episode_and_ends_the_recording_once_it_is_saved() {
    let mut p = recording(wall());
    assert_eq!(p.tick(S, &with(Command::Stop)), Step::Save);
    assert_eq!(p.tick(S + 1, &Inputs::default()), Step::Finish, "no reset after stop");
    assert!(!p.finished(), "its save is under way");
    assert_eq!(p.status(S + 1).0, recorder_state::RESETTING, "shown as a reset while saving");
    p.saved();
    assert!(p.finished());
    assert_eq!((p.saved_count(), p.status(S + 2)), (1, (recorder_state::DONE, 0.0)));
}

#[test]
fn rerecord_throws_the_episode_away_and_records_it_again() {
    let mut p = recording(wall());
    assert_eq!(p.tick(S, &with(Command::Rerecord)), Step::Discard(DiscardReason::Asked));
    assert_eq!(p.tick(4 * S, &Inputs::default()), Step::Begin);
    assert_eq!(p.saved_count(), 0);
}

#[test]
fn discard_throws_the_episode_away_and_ends_the_recording() {
    let mut p = recording(wall());
    assert_eq!(p.tick(S, &with(Command::Discard)), Step::Discard(DiscardReason::Asked));
    assert_eq!(p.tick(S + 1, &Inputs::default()), Step::Finish);
    assert!(p.finished(), "nothing to wait for");
}

#[test]
fn a_command_with_the_episodes_end_keeps_the_episode() {
    // The sim ended the episode in the same tick as a rerecord: the data is whole.
    let mut p = recording(wall());
    let both = Inputs { command: Some(Command::Rerecord), episode_over: true, ..Inputs::default() };
    assert_eq!(p.tick(S, &both), Step::Save);
}

#[test]
fn stop_or_discard_during_the_reset_ends_the_recording_and_rerecord_is_ignored() {
    for command in [Command::Stop, Command::Discard] {
        let mut p = recording(wall());
        assert_eq!(p.tick(S, &over()), Step::Save);
        assert_eq!(p.tick(2 * S, &with(command)), Step::Finish, "{command:?}");
        assert_eq!(p.tick(9 * S, &Inputs::default()), Step::Wait, "{command:?}: no episode after");
    }
    let mut p = recording(wall());
    p.tick(S, &over());
    assert_eq!(p.tick(2 * S, &with(Command::Rerecord)), Step::Wait, "nothing to rerecord");
    assert_eq!(p.tick(4 * S, &Inputs::default()), Step::Begin);
}

#[test]
fn an_episode_that_ends_before_its_first_frame_is_discarded_not_saved() {
    // `stop-recording` lands just as the reset ends and the episode begins.
    let mut p = recording(wall());
    let empty_stop = Inputs { command: Some(Command::Stop), episode_empty: true, ..Inputs::default() };
    assert_eq!(p.tick(1, &empty_stop), Step::Discard(DiscardReason::Empty));
    assert_eq!(p.tick(2, &Inputs::default()), Step::Finish);
    assert!(p.finished());
    assert_eq!(p.saved_count(), 0);
    // Ended by its own clock with no frame (a dead camera): discarded, the recording goes on.
    let mut p = recording(wall());
    assert_eq!(
        p.tick(S, &Inputs { episode_over: true, episode_empty: true, ..Inputs::default() }),
        Step::Discard(DiscardReason::Empty)
    );
    assert_eq!(p.tick(4 * S, &Inputs::default()), Step::Begin);
}

#[test]
fn once_done_every_command_is_ignored() {
    let mut p = recording(wall());
    p.tick(S, &with(Command::Discard));
    p.tick(S, &Inputs::default());
    for command in [Command::Next, Command::Stop, Command::Rerecord, Command::Discard] {
        assert_eq!(p.tick(2 * S, &with(command)), Step::Wait, "{command:?}");
        assert_eq!(p.phase(), Phase::Done);
    }
}

#[test]
fn the_runs_target_counts_the_saves_still_under_way() {
    let mut p = recording(EpisodePlan { episodes: Some(2), ..wall() });
    assert_eq!(p.tick(S, &over()), Step::Save);
    assert_eq!(p.tick(4 * S, &Inputs::default()), Step::Begin, "one of two under way");
    assert_eq!(p.tick(5 * S, &over()), Step::Save);
    assert_eq!(p.tick(5 * S + 1, &Inputs::default()), Step::Finish, "two begun: no third");
    p.saved();
    assert!(!p.finished());
    p.saved();
    assert!(p.finished());
    assert_eq!(p.saved_count(), 2);
}

#[test]
fn a_restarted_recorder_counts_what_the_run_saved_before() {
    let plan = EpisodePlan { episodes: Some(3), ..wall() };
    let mut p = EpisodePhases::new(plan.clone(), 3, 0);
    assert_eq!(p.tick(0, &Inputs::default()), Step::Finish);
    let mut p = EpisodePhases::new(plan, 2, 0);
    assert_eq!(p.tick(0, &Inputs::default()), Step::Begin, "one to go");
}

#[test]
fn a_stalled_camera_cannot_hold_a_wall_clock_episode_open() {
    let mut p = recording(wall());
    assert_eq!(p.tick(10 * S + S / 4, &Inputs::default()), Step::Wait, "frames may still come in");
    assert_eq!(p.tick(10 * S + S / 2, &Inputs::default()), Step::Save);
}

#[test]
fn a_simulated_episode_begins_and_ends_with_the_sims() {
    let sim = EpisodePlan { sim: true, ..wall() };
    let mut p = EpisodePhases::new(sim.clone(), 0, 0);
    assert_eq!(p.tick(S, &Inputs::default()), Step::Wait, "until the sim's episode begins");
    let began = Inputs { sim_episode_began: true, ..Inputs::default() };
    assert_eq!(p.tick(2 * S, &began), Step::Begin);
    assert_eq!(p.tick(100 * S, &Inputs::default()), Step::Wait, "a slow sim is waited for");
    assert_eq!(p.tick(101 * S, &over()), Step::Save);
    assert_eq!(p.tick(200 * S, &with(Command::Next)), Step::Wait, "the sim's reset cannot be cut short");
    assert_eq!(p.tick(201 * S, &began), Step::Begin);
    assert_eq!(p.tick(202 * S, &with(Command::Next)), Step::Save, "but its episode can");
}

#[test]
fn stopping_the_run_keeps_an_episode_with_a_second_of_data() {
    let mut p = recording(wall());
    assert_eq!(p.stop(0.5), Some(Step::Discard(DiscardReason::TooShort)));
    assert!(p.finished());
    let mut p = recording(wall());
    assert_eq!(p.stop(1.0), Some(Step::Save));
    assert!(!p.finished());
    let mut p = recording(wall());
    p.tick(S, &over());
    assert_eq!(p.stop(5.0), None, "resetting: no episode in hand");
}

#[test]
fn the_status_gives_the_phase_and_the_time_left_in_it() {
    let mut p = recording(wall());
    assert_eq!(p.status(4 * S), (recorder_state::RECORDING, 6.0));
    p.tick(4 * S, &over());
    assert_eq!(p.status(5 * S), (recorder_state::RESETTING, 2.0));
    assert_eq!(p.status(9 * S), (recorder_state::RESETTING, 0.0));
}

#[test]
fn command_codes_map_to_commands_and_setting_the_task_is_none_of_them() {
    use crate::msg::recorder_command as code;
    assert_eq!(Command::from_code(code::NEXT), Some(Command::Next));
    assert_eq!(Command::from_code(code::STOP), Some(Command::Stop));
    assert_eq!(Command::from_code(code::RERECORD), Some(Command::Rerecord));
    assert_eq!(Command::from_code(code::DISCARD), Some(Command::Discard));
    assert_eq!(Command::from_code(code::SET_TASK), None);
    assert_eq!(Command::from_code(77), None);
}

#[test]
fn an_episode_that_lost_a_camera_is_kept_or_discarded_as_the_setup_says() {
    let lost = Inputs { episode_over: true, camera_lost: true, ..Inputs::default() };
    let mut p = recording(wall());
    assert_eq!(p.tick(S, &lost), Step::Save, "marked, kept");
    let mut p = recording(EpisodePlan { discard_camera_loss: true, ..wall() });
    assert_eq!(p.tick(S, &lost), Step::Discard(DiscardReason::CameraLost));
    // The next one is recorded as usual, and it counts toward the target.
    assert_eq!(p.tick(4 * S, &Inputs::default()), Step::Begin);
    assert_eq!(p.tick(5 * S, &over()), Step::Save);
}
