//! What an operator can ask of a run, wherever it comes from: the window's
//! buttons and keys, a control script, stdin, a signal or the e-stop file.
//! One type, so the window can do nothing a headless run cannot.

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    EStop,
    Hold,
    Teleop,
    /// Followers execute the policy's action chunks.
    Policy,
    /// Recording: save this episode, go on to the next.
    Next,
    /// Recording: throw this episode away and record it again.
    Rerecord,
    /// Recording: throw this episode away and stop recording.
    Discard,
    /// Recording: save this episode and stop recording.
    StopRecording,
    /// Recording: the task text of the episodes from the next one on.
    Task(String),
}

impl Command {
    /// A control-script or stdin word (`estop`, `t`, `stop-recording`, …);
    /// `task TEXT` is parsed by the caller.
    pub fn parse(word: &str) -> Option<Command> {
        match word {
            "estop" | "e-stop" | "e" => Some(Command::EStop),
            "hold" | "h" => Some(Command::Hold),
            "teleop" | "resume" | "t" => Some(Command::Teleop),
            "policy" | "p" => Some(Command::Policy),
            "next" | "n" => Some(Command::Next),
            "rerecord" | "r" => Some(Command::Rerecord),
            "discard" => Some(Command::Discard),
            "stop-recording" => Some(Command::StopRecording),
            _ => None,
        }
    }
}
